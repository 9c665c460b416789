"""Helpers for the workflow's thin scripts: logging to the rule's log file, failing a job
with one line."""

from __future__ import annotations

import logging
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def logged(log_path: str | os.PathLike) -> Iterator[logging.Logger]:
    """Send the ``spineflow`` logger to ``log_path`` for the duration of the block."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(log_path, mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger = logging.getLogger("spineflow")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield logger
    finally:
        logger.removeHandler(handler)
        handler.close()


@contextmanager
def failing_job(stage: str, subject: str | None = None) -> Iterator[None]:
    """End the job with a one-line reason (exit code 1, no traceback) when a stage failed
    for an environmental reason (:class:`spineflow.stage.EnvironmentFailure`, an
    ``OSError``, ``MemoryError`` or interrupt): Snakemake then removes the job's outputs and
    ``--retries`` or a rerun redoes it."""
    from .stage import EnvironmentFailure, one_line

    try:
        yield
    except EnvironmentFailure as error:
        logging.getLogger("spineflow").error("job failed: %s", error)
        sys.exit(f"spineflow: {error}")
    except (OSError, MemoryError) as error:
        message = one_line(error, subject, stage)
        logging.getLogger("spineflow").error("job failed: %s", message)
        sys.exit(f"spineflow: {message}")
