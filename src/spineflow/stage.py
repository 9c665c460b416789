"""Per-subject stage bookkeeping: atomic output folders, status records, failure classes.

Every per-subject stage writes its outputs into a hidden temporary folder beside the
final one and renames it into place only when complete (:mod:`spineflow.io.atomic`), so an
interrupted run never leaves a half-written output. Each output folder holds a
``manifest.json`` whose ``status`` is ``ok``, ``failed`` (this stage could not process the
subject; ``error`` is a one-line reason naming subject, file and problem) or ``skipped``
(an earlier stage failed).

Failure classes (``failure_class`` in the manifest and in ``status.json``):

``input``
    :class:`~spineflow.io.labels.SubjectInputError`: the subject's files cannot be used. The
    same input fails the same way every time, so it is recorded, the job succeeds and the
    cohort and its report go on.
``internal``
    Any other exception (a bug in spineflow or a library, also a native crash of the stage
    process: SIGSEGV, SIGABRT, SIGFPE, SIGILL). It would fail again on a retry, so it is
    recorded like an input problem (the report lists it) and the job succeeds; after a fix,
    delete the subject's results folder (or ``--forcerun``) to redo it.
``environment``
    The machine, not the subject: ``OSError`` (disk full, I/O error, quota, a file where a
    folder belongs, permissions), ``MemoryError``, ``ImportError`` (a broken installation),
    an interrupt (Ctrl-C, SIGTERM from the scheduler, also when a library turns it into
    another exception), or the stage process killed by a signal (the OOM killer's SIGKILL,
    SIGTERM, SIGXCPU, SIGBUS). Nothing is recorded and nothing final-named is written: the
    job fails with a one-line reason, so Snakemake's ``--retries`` or a plain rerun does the
    subject again.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import re
import signal
import sys
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from .io import atomic
from .io.atomic import atomic_folder, remove_stale_temporaries  # noqa: F401 (re-exported)
from .io.labels import SubjectInputError

MANIFEST = "manifest.json"
FAILURE_CLASSES = ("input", "internal", "environment")
EXIT_ENVIRONMENT = 75  # EX_TEMPFAIL: the stage process failed for an environmental reason
EXIT_INTERNAL = 70  # EX_SOFTWARE: an exception escaped the stage's own recording
# a stage process killed by one of these was killed from outside (not a crash of its own)
ENVIRONMENT_SIGNALS = frozenset(
    {
        signal.SIGKILL,
        signal.SIGTERM,
        signal.SIGINT,
        signal.SIGHUP,
        signal.SIGQUIT,
        signal.SIGXCPU,
        signal.SIGXFSZ,
        signal.SIGBUS,
        signal.SIGPIPE,
        signal.SIGALRM,
        signal.SIGUSR1,
        signal.SIGUSR2,
    }
)
INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
log = logging.getLogger("spineflow")

# signals this process received while a stage ran (set by the handlers run_isolated installs)
_received: list[int] = []


class StageInterrupted(BaseException):
    """SIGTERM or SIGHUP arrived while a stage ran (Ctrl-C raises KeyboardInterrupt)."""


class EnvironmentFailure(RuntimeError):
    """A stage failed for an environmental reason; the message is one line naming subject,
    stage, file and problem. The job must fail so that a retry or a rerun redoes it."""


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as JSON atomically (temporary name, then rename)."""
    atomic.write_text(path, json.dumps(data, indent=1, sort_keys=True, default=_json_default) + "\n")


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


def _chain(error: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        yield error
        error = error.__cause__ or (None if error.__suppress_context__ else error.__context__)


def failure_class(error: BaseException) -> str:
    """``input``, ``internal`` or ``environment`` (see the module docstring)."""
    if _received:
        return "environment"
    for link in _chain(error):
        if isinstance(link, SubjectInputError):
            return "input"
        if not isinstance(link, Exception):  # KeyboardInterrupt, SystemExit, StageInterrupted
            return "environment"
        if isinstance(link, (OSError, MemoryError, ImportError, EnvironmentFailure)):
            return "environment"
    return "internal"


_TEMPORARY = re.compile(r"/\.([^/]+?)\.[A-Za-z0-9_]{8}\.tmp(?=/|$|'|\s)")


def _final_names(text: str) -> str:
    """``.../.raw.ab12cd34.tmp/x.ply`` -> ``.../raw/x.ply``: name the output, not its temporary."""
    return _TEMPORARY.sub(r"/\1", text)


def one_line(
    error: BaseException,
    subject: str | None = None,
    stage: str | None = None,
    writing: Sequence[str | os.PathLike] = (),
) -> str:
    """A one-line reason for ``error``: an input error's own message (it names subject, file
    and problem); otherwise subject, stage, the file involved and the problem. ``writing``
    names the outputs being written, for an ``OSError`` that carries no file name (a failed
    ``write()``)."""
    if isinstance(error, SubjectInputError):
        return str(error)
    kind = failure_class(error)
    text = _final_names(" ".join(str(error).split())) or type(error).__name__
    if isinstance(error, OSError):
        if error.filename:
            name = _final_names(str(error.filename))
            if name not in text:
                text = f"{name}: {text}"
        elif writing:
            text = f"{text} (while writing {', '.join(str(w) for w in writing)})"
    if isinstance(error, MemoryError):
        text = f"out of memory{': ' + text if text != 'MemoryError' else ''}"
    where = f"subject {subject or '?'}: " + (f"{stage} stage: " if stage else "")
    label = "internal error" if kind == "internal" else "environment"
    if isinstance(error, EnvironmentFailure):
        return text
    return f"{where}{label} ({type(error).__name__}): {text}"


@contextmanager
def recorded_failure(manifest: dict, subject: str, stage: str) -> Iterator[None]:
    """Turn an input or internal exception inside the block into ``manifest['status'] =
    'failed'`` (with ``error`` and ``failure_class``); re-raise an environmental one.

    The traceback goes to the log; the stage still writes its (empty) outputs so the
    rest of the cohort and the report go on.
    """
    try:
        yield
    except Exception as error:  # one bad subject must never stop the cohort
        kind = failure_class(error)
        if kind == "environment":
            raise
        manifest["status"] = "failed"
        manifest["error"] = one_line(error, subject, stage)
        manifest["failure_class"] = kind
        log.error(
            "subject %s: stage %s failed: %s\n%s", subject, stage, manifest["error"], traceback.format_exc()
        )


def _on_interrupt(signum: int, frame: Any) -> None:
    if _received:
        return  # already unwinding from the first one
    _received.append(signum)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise StageInterrupted(signal.Signals(signum).name)


def _stage_child(
    stage_function: Callable[..., Any],
    args: tuple,
    kwargs: dict,
    subject: str,
    stage: str,
    writing: Sequence[str],
    connection: Any,
) -> None:
    """Body of the stage process: run the stage, report an escaping failure, exit."""
    _received.clear()
    for signum in INTERRUPT_SIGNALS:
        signal.signal(signum, _on_interrupt)
    try:
        stage_function(*args, **kwargs)
    except BaseException as error:  # the process ends here either way
        kind = failure_class(error)
        if _received:
            message = f"subject {subject}: {stage} stage: interrupted by {signal.Signals(_received[0]).name}"
        else:
            message = one_line(error, subject, stage, writing)
        log.error("%s\n%s", message, traceback.format_exc())
        try:
            connection.send((kind, message))
        except BaseException:
            pass
        sys.exit(EXIT_ENVIRONMENT if kind == "environment" else EXIT_INTERNAL)


def run_isolated(
    stage_function: Callable[..., Any],
    *args: Any,
    subject: str,
    stage: str,
    folders: Sequence[str | os.PathLike] = (),
    status_files: Sequence[str | os.PathLike] = (),
    **kwargs: Any,
) -> int:
    """Run ``stage_function(*args, **kwargs)`` in a forked child process.

    Environmental failures (see the module docstring: an ``OSError``, ``MemoryError`` or
    interrupt in the child, the child killed by SIGKILL/SIGTERM/...) raise
    :class:`EnvironmentFailure` here, with nothing recorded, so the job fails and is redone.
    SIGINT/SIGTERM/SIGHUP arriving here are passed on to the child (as SIGTERM) and end the
    same way. A crash of the child's own (SIGSEGV, SIGABRT, ...: a native bug in a mesh
    library) or an exception escaping the stage is an internal error: the subject is
    recorded as ``failed`` in a manifest in each of ``folders`` (written atomically,
    replacing whatever the child left) and in each JSON ``status_files``, and this returns
    normally, so the job succeeds and the cohort and its report go on. Returns the child's
    exit code (0: the stage ran; its own outputs stand).
    """
    context = multiprocessing.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    child = context.Process(
        target=_stage_child,
        args=(
            stage_function,
            args,
            kwargs,
            subject,
            stage,
            [str(f) for f in [*folders, *status_files]],
            sender,
        ),
        name=f"{stage}-{subject}",
    )
    received: list[int] = []

    def forward(signum: int, frame: Any) -> None:
        received.append(signum)
        if child.pid is not None and child.exitcode is None:
            try:
                os.kill(child.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    previous = {}
    if threading_main():
        previous = {signum: signal.signal(signum, forward) for signum in INTERRUPT_SIGNALS}
    try:
        child.start()
        sender.close()
        child.join()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    try:
        report = receiver.recv() if receiver.poll() else None
    except (EOFError, OSError):  # the child ended without a word (ok, or killed)
        report = None
    receiver.close()
    code = child.exitcode
    if received:
        raise EnvironmentFailure(
            f"subject {subject}: {stage} stage interrupted by "
            f"{signal.Signals(received[0]).name}: nothing recorded, "
            "rerun to redo it"
        )
    if code == 0:
        return 0
    if code == EXIT_ENVIRONMENT:
        message = report[1] if report else f"subject {subject}: {stage} stage failed"
        raise EnvironmentFailure(message)
    if code is not None and code < 0 and -code in ENVIRONMENT_SIGNALS:
        how = f"killed by signal {signal.Signals(-code).name}"
        if -code == signal.SIGKILL:
            how += " (out of memory, or a time limit?)"
        raise EnvironmentFailure(
            f"subject {subject}: the {stage} stage process was {how}: nothing recorded, rerun to redo it"
        )
    if code is not None and code < 0:
        how = f"killed by signal {signal.Signals(-code).name}"
    elif report:
        how = f"failed: {report[1]}"
    else:
        how = f"exited with code {code}"
    error = f"subject {subject}: internal error: the {stage} stage process {how}"
    log.error("%s", error)
    record = {
        "subject": subject,
        "stage": stage,
        "status": "failed",
        "error": error,
        "failure_class": "internal",
    }
    for final in folders:
        with atomic_folder(final) as folder:
            write_json(folder / MANIFEST, record)
    for path in status_files:
        write_json(path, {**record, "notes": []})
    return code if code is not None else 1


def threading_main() -> bool:
    """True in the main thread (only there can signal handlers be installed)."""
    import threading

    return threading.current_thread() is threading.main_thread()
