"""The sample sheet: one row per subject, checked row by row.

A bad row (unsafe or duplicate subject id, unknown scheme, missing column value)
is rejected with a one-line reason instead of stopping the cohort; the report lists
rejected rows. Relative paths in the sheet resolve against the sheet's folder.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .labels import SCHEMES, parse_level

SUBJECT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
COLUMNS = ("subject", "segmentation", "scheme", "discs", "first_level", "label")


@dataclass(frozen=True)
class Sample:
    """One usable row: ``segmentation`` and ``discs`` are absolute paths; ``first_level``
    (vertebra label of the most cranial component) and ``label`` (foreground label) are
    set only for scheme ``binary``."""

    subject: str
    segmentation: str
    scheme: str = "spineps"
    discs: str | None = None
    first_level: int | None = None
    label: int | None = None
    row: int = 0  # line number in the sheet (the header is line 1)


@dataclass(frozen=True)
class RejectedRow:
    """A sheet row that cannot be run, with its (unsafe, so escape it) subject text.

    ``stage`` is ``sample sheet`` for a bad row, ``output folder`` for a subject whose
    results folder cannot be written (:mod:`spineflow.io.outputs`)."""

    row: int
    subject: str
    reason: str
    stage: str = "sample sheet"


class SampleSheetError(ValueError):
    """The sheet as a whole is unusable (missing, unreadable, no subject column)."""


def subject_id_problem(subject: str) -> str | None:
    """Why ``subject`` cannot name a results folder, or None if it can."""
    if not subject:
        return "empty subject id"
    if ".." in subject:
        return "subject id contains '..'"
    if not SUBJECT_ID.match(subject):
        return (
            "subject id may use only letters, digits, '.', '_' and '-', must not start with "
            "'.' or '-' and must be at most 128 characters (no spaces, slashes or markup)"
        )
    return None


def read_sample_sheet(path: str | os.PathLike) -> tuple[list[Sample], list[RejectedRow]]:
    """Read a TSV sample sheet; return usable samples and rejected rows.

    Columns: ``subject``, ``segmentation``, optional ``scheme`` (default ``spineps``),
    optional ``discs``, and for scheme ``binary`` ``first_level`` (required: ``T11`` or a
    label) and optional ``label``. Rows sharing a subject id are all rejected (which one is meant
    cannot be known). Raises :class:`SampleSheetError` for an unusable sheet.
    """
    path = Path(path)
    if not path.is_file():
        raise SampleSheetError(f"sample sheet {path} does not exist")
    try:
        table = pd.read_csv(path, sep="\t", dtype=str, keep_default_na=False, comment=None)
    except Exception as error:
        raise SampleSheetError(f"sample sheet {path} cannot be read as TSV: {error}") from None
    table.columns = [str(c).strip() for c in table.columns]
    missing = [c for c in ("subject", "segmentation") if c not in table.columns]
    if missing:
        raise SampleSheetError(f"sample sheet {path} lacks column(s) {', '.join(missing)}")
    unknown = [c for c in table.columns if c not in COLUMNS]
    if unknown:
        raise SampleSheetError(
            f"sample sheet {path} has unknown column(s) {', '.join(unknown)} (known: {', '.join(COLUMNS)})"
        )
    base = path.parent.resolve()
    counts = table["subject"].str.strip().value_counts()
    samples: list[Sample] = []
    rejected: list[RejectedRow] = []
    for row_number, row in enumerate(table.to_dict("records"), start=2):
        subject = row["subject"].strip()
        reason = subject_id_problem(subject)
        if reason is None and counts.get(subject, 0) > 1:
            reason = f"subject id {subject!r} appears {counts[subject]} times in the sheet"
        scheme = (row.get("scheme") or "").strip() or "spineps"
        if reason is None and scheme not in SCHEMES:
            reason = f"unknown scheme {scheme!r} (known: {', '.join(SCHEMES)})"
        segmentation = row["segmentation"].strip()
        if reason is None and not segmentation:
            reason = "no segmentation path"
        first_level, label = None, None
        if reason is None:
            first_level, label, reason = _binary_columns(row, scheme)
        if reason is not None:
            rejected.append(RejectedRow(row_number, subject, reason))
            continue
        discs = (row.get("discs") or "").strip() or None
        samples.append(
            Sample(
                subject,
                str(base / segmentation),
                scheme,
                None if discs is None else str(base / discs),
                first_level,
                label,
                row_number,
            )
        )
    return samples, rejected


def _binary_columns(row: dict, scheme: str) -> tuple[int | None, int | None, str | None]:
    """(first_level, label, reason) of a row: the two columns count only for ``binary``."""
    first_text = (row.get("first_level") or "").strip()
    label_text = (row.get("label") or "").strip()
    if scheme != "binary":
        if first_text or label_text:
            return None, None, f"first_level and label are only used with scheme 'binary', not {scheme!r}"
        return None, None, None
    if not first_text:
        return (
            None,
            None,
            ("scheme 'binary' needs a first_level (the level of the most cranial component, e.g. T11)"),
        )
    try:
        first_level = parse_level(first_text)
    except ValueError as error:
        return None, None, f"first_level: {error}"
    if label_text and not (label_text.isdigit() and 0 < int(label_text) <= 32767):
        return None, None, f"label {label_text!r} is not a positive integer label"
    return first_level, int(label_text) if label_text else None, None
