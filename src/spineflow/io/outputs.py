"""The per-subject output tree, checked before any job: is there room to write it?

A stray file where a subject's folder belongs, or an existing output folder that cannot be
written (read-only file system, immutable flag, permissions), would otherwise stop the
whole Snakemake run when the job is prepared, or leave a half-replaced folder. The workflow
checks every subject's tree when it starts (a few ``lstat``/``access`` calls per subject)
and fails only that subject, with a one-line reason; the cohort and the report go on.
"""

from __future__ import annotations

import os
from pathlib import Path

# folders and files of results/{subject} (see README "Outputs")
SUBJECT_FOLDERS = (
    "meshes",
    "meshes/raw",
    "meshes/smoothed",
    "meshes/conventional",
    "interfaces",
    "qc",
    "logs",
)
SUBJECT_FILES = ("status.json",)


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def _kind(path: Path) -> str:
    return "a symbolic link" if path.is_symlink() else "a file"


def subject_output_problem(results: str | os.PathLike, subject: str) -> str | None:
    """Why ``results/subject`` cannot hold the subject's outputs, or None if it can.

    Problems: something other than a folder where one of :data:`SUBJECT_FOLDERS` belongs
    (or where the subject folder belongs), a folder where ``status.json`` belongs, or an
    existing folder of the tree that cannot be written (its replacement could not be
    renamed into place). Only ``lstat`` and ``access``: nothing is created.
    """
    root = Path(results) / subject
    if not (root.exists() or root.is_symlink()):
        return None
    if not root.is_dir():  # a link to a folder is used as it is
        return f"{root} is {_kind(root)}, not a folder: move it away to process {subject}"
    if not _writable(root):
        return f"{root} is not writable (read-only, immutable or permissions)"
    for name in SUBJECT_FOLDERS:
        path = root / name
        if path.is_symlink() and not path.exists():
            return f"{path} is a dangling symbolic link where a folder belongs: remove it"
        if not path.exists():
            continue
        if not path.is_dir():
            return f"{path} is {_kind(path)}, not a folder: move it away to process {subject}"
        if not _writable(path):
            return f"{path} is not writable (read-only, immutable or permissions)"
    for name in SUBJECT_FILES:
        path = root / name
        if path.is_dir():
            return f"{path} is a folder where a file belongs: move it away"
    return None


def output_root_problem(path: str | os.PathLike, what: str) -> str | None:
    """Why folder ``path`` (the results folder, a report's folder) cannot be written to:
    a file on the way, or its nearest existing ancestor not writable. None if it can."""
    path = Path(path)
    probe = path
    while not (probe.exists() or probe.is_symlink()):
        if probe.parent == probe:
            return None
        probe = probe.parent
    if not probe.is_dir():
        return f"{what} {path}: {probe} is {_kind(probe)}, not a folder"
    if not _writable(probe):
        return f"{what} {path}: {probe} is not writable (read-only, immutable or permissions)"
    return None
