"""Atomic writes: every file and output folder spineflow writes goes through this module.

A file is written to a hidden temporary sibling (``.NAME.XXXX.tmp``) and renamed over the
final name only when complete; an output folder is filled as a hidden temporary sibling
folder and swapped in the same way. An interrupted or failed write therefore never leaves a
half-written file or folder under the final name, and a finished folder is never emptied
before its replacement is complete.

Permissions follow the user's umask: ``tempfile.mkstemp``/``mkdtemp`` create 0600 files and
0700 folders whatever the umask, so each temporary gets the mode a plain ``open``/``mkdir``
would have given it (0644 / 0755 under umask 022) before it is renamed into place.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

TEMPORARY_SUFFIX = ".tmp"


def current_umask() -> int:
    """The process's umask (read from /proc on Linux, else set and restored)."""
    try:
        with open("/proc/self/status") as stream:
            for line in stream:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new regular file under the current umask (0644 under umask 022)."""
    return 0o666 & ~current_umask()


def folder_mode() -> int:
    """Mode of a new folder under the current umask (0755 under umask 022)."""
    return 0o777 & ~current_umask()


def temporary_sibling(path: str | os.PathLike, suffix: str = "") -> Path:
    """Create an empty hidden temporary file beside ``path`` (mode from the umask).

    Its name is ``.{name}.XXXX.tmp{suffix}``; ``suffix`` keeps an extension a writer needs
    (``.nii.gz`` makes nibabel compress). The caller renames or removes it.
    """
    path = Path(path)
    handle, name = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX + suffix, dir=path.parent
    )
    try:
        os.fchmod(handle, file_mode())
    finally:
        os.close(handle)
    return Path(name)


@contextmanager
def atomic_file(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s content to; it replaces ``path`` when the
    block succeeds and is removed when it raises (``path`` is then left as it was)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_sibling(path, suffix)
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path) as temporary:
        temporary.write_bytes(data)


def write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (no newline translation)."""
    with atomic_file(path) as temporary:
        with open(temporary, "w", encoding=encoding, newline="") as stream:
            stream.write(text)


def remove_stale_temporaries(folder: str | os.PathLike) -> None:
    """Delete temporaries that an interrupted earlier attempt left beside ``folder``."""
    folder = Path(folder)
    for stale in folder.parent.glob(f".{folder.name}.*{TEMPORARY_SUFFIX}"):
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)


@contextmanager
def atomic_folder(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``final`` when the block succeeds.

    The temporary folder (``.{name}.XXXX.tmp`` beside ``final``, mode from the umask) is
    renamed into place only when complete. An existing ``final`` is first renamed aside
    (``.{name}.old.XXXX.tmp``) and deleted only after the new folder is in place: a finished
    folder is never emptied before its replacement is complete, and if it cannot be moved
    (read-only or immutable) the error is raised with ``final`` untouched. On an exception
    the temporary folder is removed and ``final`` is left as it was.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    if (final.exists() or final.is_symlink()) and not final.is_dir():
        raise NotADirectoryError(f"{final} is a file, not a folder: move it away")
    remove_stale_temporaries(final)
    temporary = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=TEMPORARY_SUFFIX, dir=final.parent))
    old: Path | None = None
    try:
        os.chmod(temporary, folder_mode())
        yield temporary
        if final.exists() or final.is_symlink():
            old = Path(
                tempfile.mkdtemp(prefix=f".{final.name}.old.", suffix=TEMPORARY_SUFFIX, dir=final.parent)
            )
            os.replace(final, old / final.name)
        try:
            os.replace(temporary, final)
        except BaseException:
            if old is not None:  # put the finished folder back
                os.replace(old / final.name, final)
            raise
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)
        if old is not None and old.exists():
            shutil.rmtree(old, ignore_errors=True)
