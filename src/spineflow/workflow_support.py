"""Helpers for the workflow's thin scripts: logging to the rule's log file."""

from __future__ import annotations

import logging
import os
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
