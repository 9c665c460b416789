"""Level tables: config values that depend on the vertebra label.

A level table is a list of rows ``{"labels": [first, last], "value": v}``; a label takes
the first row whose range holds it, else the row nearest to it by label number (the
paper's Table 2 covers labels 5-23 only). A row for a single label placed before the
range rows therefore overrides that label. Labels are the SPINEPS/VerSe vertebra labels
(or instance numbers, which then apply by number).

The contact-distance table (config key ``contact_threshold_mm``) lives here once: the
endplate selection of every vertebra preset, the disc interface and QC's interface zone
all read it through :func:`contact_threshold_mm`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any


def level_value(value: Any, label: int, where: str) -> Any:
    """One value for ``label`` from a scalar or a level table (see the module docstring).

    Raises
    ------
    ValueError
        A malformed table; ``where`` (the config key) names it in the message.
    """
    if not isinstance(value, list):
        return value
    if not value:
        raise ValueError(f"{where}: level table is empty")
    best = None
    for row in value:
        if not isinstance(row, Mapping) or set(row) != {"labels", "value"}:
            raise ValueError(
                f"{where}: each level row must be {{labels: [first, last], value: v}}, got {row!r}"
            )
        labels = row["labels"]
        if (
            not isinstance(labels, (list, tuple))
            or len(labels) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in labels)
            or labels[0] > labels[1]
        ):
            raise ValueError(
                f"{where}: row labels must be [first, last] integers with first <= last, got {labels!r}"
            )
        gap = max(labels[0] - label, label - labels[1], 0)
        if best is None or gap < best[0]:
            best = (gap, row["value"])
    return best[1]


def positive_level_value(value: Any, label: int, where: str) -> float:
    """:func:`level_value` of ``label`` that must be a number > 0 (``where`` names the key).

    Raises
    ------
    ValueError
        A malformed table, or a value that is not a number > 0.
    """
    found = level_value(value, int(label), where)
    if isinstance(found, bool) or not isinstance(found, (int, float)) or not found > 0:
        raise ValueError(f"{where}: must be > 0 (a number), got {found!r} (label {label})")
    return float(found)


def contact_threshold_mm(table: Sequence[Mapping[str, Any]], vertebra_label: int) -> float:
    """Contact distance threshold in mm of ``vertebra_label`` from the config's
    ``contact_threshold_mm`` level table."""
    return positive_level_value(list(table), vertebra_label, "contact_threshold_mm")


LEVEL_ROW_SCHEMA: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "required": ["labels", "value"],
    "properties": {"labels": {"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2}},
}


def level_table_schema(value_schema: dict[str, Any]) -> dict[str, Any]:
    """JSON schema of a level table whose values follow ``value_schema``."""
    row = {**LEVEL_ROW_SCHEMA, "properties": {**LEVEL_ROW_SCHEMA["properties"], "value": value_schema}}
    return {"type": "array", "minItems": 1, "items": row}
