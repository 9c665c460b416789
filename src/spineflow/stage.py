"""Per-subject stage bookkeeping: atomic output folders and status records.

Every per-subject stage writes its outputs into a hidden temporary folder beside the
final one and renames it into place only when complete, so an interrupted run never
leaves a half-written output. Each output folder holds a ``manifest.json`` whose
``status`` is ``ok``, ``failed`` (this stage could not process the subject; ``error``
is a one-line reason naming subject, file and problem) or ``skipped`` (an earlier
stage failed).
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import shutil
import signal
import tempfile
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from .io.labels import SubjectInputError

MANIFEST = "manifest.json"
log = logging.getLogger("spineflow")


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as JSON atomically (temporary name, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w") as stream:
            json.dump(data, stream, indent=1, sort_keys=True, default=_json_default)
            stream.write("\n")
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "__dict__"):
        return vars(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def read_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of a stage output folder; a missing one reads as ``failed``."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return {"status": "failed", "error": f"{path} is missing"}
    with open(path) as stream:
        return json.load(stream)


def remove_stale_temporaries(folder: Path) -> None:
    """Delete temporaries that an interrupted earlier attempt left beside ``folder``."""
    for stale in folder.parent.glob(f".{folder.name}.*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)


@contextmanager
def atomic_folder(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``final`` when the block succeeds.

    On an exception the temporary folder is removed and ``final`` is left untouched.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(final)
    temporary = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        yield temporary
        if final.exists():
            shutil.rmtree(final)
        os.replace(temporary, final)
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)


def one_line(error: BaseException) -> str:
    """A one-line reason for ``error``: its message, or its type for an internal error."""
    if isinstance(error, SubjectInputError):
        return str(error)
    text = " ".join(str(error).split()) or type(error).__name__
    return f"internal error ({type(error).__name__}): {text}"


@contextmanager
def recorded_failure(manifest: dict, subject: str, stage: str) -> Iterator[None]:
    """Turn an exception inside the block into ``manifest['status'] = 'failed'``.

    The traceback goes to the log; the stage still writes its (empty) outputs so the
    rest of the cohort and the report go on.
    """
    try:
        yield
    except Exception as error:  # one bad subject must never stop the cohort
        manifest["status"] = "failed"
        manifest["error"] = one_line(error)
        log.error("subject %s: stage %s failed: %s\n%s", subject, stage, manifest["error"],
                  traceback.format_exc())


def run_isolated(stage_function: Callable[..., Any], *args: Any, subject: str, stage: str,
                 folders: Sequence[str | os.PathLike] = (),
                 status_files: Sequence[str | os.PathLike] = (), **kwargs: Any) -> int:
    """Run ``stage_function(*args, **kwargs)`` in a forked child process.

    A crash that no ``except`` can catch (a native abort or segfault in a mesh library, the
    kernel's OOM killer) then kills only the child: the parent records the subject as
    ``failed`` in a manifest in each of ``folders`` (written atomically, replacing whatever
    the child left) and in each JSON ``status_files``, and returns normally, so the job
    succeeds and the cohort and its report go on. Returns the child's exit code (0: the
    stage ran; its own outputs stand).
    """
    child = multiprocessing.get_context("fork").Process(
        target=stage_function, args=args, kwargs=kwargs, name=f"{stage}-{subject}")
    child.start()
    child.join()
    if child.exitcode == 0:
        return 0
    if child.exitcode is not None and child.exitcode < 0:
        how = f"killed by signal {signal.Signals(-child.exitcode).name}"
        if -child.exitcode == signal.SIGKILL:
            how += " (out of memory?)"
    else:
        how = f"exited with code {child.exitcode}"
    error = f"subject {subject}: internal error: the {stage} stage process {how}"
    log.error("%s", error)
    record = {"subject": subject, "stage": stage, "status": "failed", "error": error}
    for final in folders:
        with atomic_folder(final) as folder:
            write_json(folder / MANIFEST, record)
    for path in status_files:
        write_json(path, {**record, "notes": []})
    return child.exitcode if child.exitcode is not None else 1
