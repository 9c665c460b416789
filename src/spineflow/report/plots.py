"""Inline SVG box plots of one QC metric per vertebral level and mesh variant."""

from __future__ import annotations

import html
import math

import numpy as np
import pandas as pd

from ..io.labels import CRANIOCAUDAL_ORDER, LEVEL_NAMES, vertebra_below

VARIANT_COLOURS = {"raw": "#8c8c8c", "smoothed": "#1f77b4", "conventional": "#d62728"}


def level_name(kind: str, label: int) -> str:
    """``L1`` for vertebra 20, ``L1-L2`` for disc 120."""
    if kind == "vertebra":
        return LEVEL_NAMES.get(label, str(label))
    above = label - 100
    below = vertebra_below(above) if above in CRANIOCAUDAL_ORDER else None
    return f"{LEVEL_NAMES.get(above, above)}-{LEVEL_NAMES.get(below, '?') if below else '?'}"


def _nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    if not math.isfinite(low) or not math.isfinite(high):
        return [0.0]
    if high <= low:
        pad = 0.05 * max(abs(low), 1.0)
        low, high = low - pad, high + pad
    step = 10 ** math.floor(math.log10((high - low) / count))
    for factor in (1, 2, 5, 10):
        if (high - low) / (step * factor) <= count:
            step *= factor
            break
    first = math.floor(low / step) * step
    return [first + i * step for i in range(int(math.ceil((high - first) / step)) + 1)]


def level_box_plot(
    frame: pd.DataFrame, metric: str, kind: str, variants: tuple[str, ...], title: str, unit: str
) -> str:
    """An SVG box plot (min, quartiles, median, max per level and variant) or '' if no data.

    ``frame`` holds QC rows (columns ``kind``, ``label``, ``variant`` and ``metric``).
    """
    if metric not in frame:
        return ""
    rows = frame[(frame["kind"] == kind) & frame["variant"].isin(variants)].copy()
    rows["value"] = pd.to_numeric(rows[metric], errors="coerce")
    rows = rows[np.isfinite(rows["value"])]
    if rows.empty:
        return ""

    def order(label: int) -> int:
        vertebra = label if kind == "vertebra" else label - 100
        return CRANIOCAUDAL_ORDER.index(vertebra) if vertebra in CRANIOCAUDAL_ORDER else 99

    labels = sorted(rows["label"].astype(int).unique(), key=order)
    present = [v for v in variants if (rows["variant"] == v).any()]
    box, gap = 10, 8
    group = max(len(present) * box + gap, 44 if kind == "disc" else 28)  # room for the level name
    left, top, bottom = 56, 10, 34
    width = left + max(len(labels) * group, 110 * len(present)) + 10
    height = 200
    low, high = float(rows["value"].min()), float(rows["value"].max())
    ticks = _nice_ticks(low, high)
    y0, y1 = min(ticks[0], low), max(ticks[-1], high)
    span = (y1 - y0) or 1.0

    def y(value: float) -> float:
        return top + (height - top - bottom) * (1.0 - (value - y0) / span)

    parts = [
        f'<svg width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" role="img" data-metric="{html.escape(metric)}">'
    ]
    for tick in ticks:
        parts.append(
            f'<line x1="{left}" x2="{width - 10}" y1="{y(tick):.1f}" y2="{y(tick):.1f}" '
            f'stroke="#e5e5e5"/><text x="{left - 4}" y="{y(tick) + 4:.1f}" '
            f'text-anchor="end">{tick:.4g}</text>'
        )
    parts.append(
        f'<text x="12" y="{(height - bottom) / 2:.0f}" transform="rotate(-90 12 '
        f'{(height - bottom) / 2:.0f})" text-anchor="middle">{html.escape(unit)}</text>'
    )
    for i, label in enumerate(labels):
        x_group = left + i * group + (group - len(present) * box) / 2
        parts.append(
            f'<text x="{x_group + len(present) * box / 2:.1f}" y="{height - bottom + 14}" '
            f'text-anchor="middle">{html.escape(level_name(kind, int(label)))}</text>'
        )
        for j, variant in enumerate(present):
            values = rows[(rows["label"] == label) & (rows["variant"] == variant)]["value"].to_numpy()
            if not len(values):
                continue
            q0, q1, q2, q3, q4 = np.percentile(values, [0, 25, 50, 75, 100])
            x = x_group + j * box
            colour = VARIANT_COLOURS.get(variant, "#444")
            tip = html.escape(
                f"{level_name(kind, int(label))} {variant}: n={len(values)}, "
                f"median={q2:.4g}, min={q0:.4g}, max={q4:.4g} {unit}"
            )
            parts.append(
                f'<g><title>{tip}</title>'
                f'<line x1="{x + box / 2:.1f}" x2="{x + box / 2:.1f}" y1="{y(q4):.1f}" y2="{y(q0):.1f}" '
                f'stroke="{colour}"/>'
                f'<rect x="{x + 1:.1f}" y="{y(q3):.1f}" width="{box - 2}" '
                f'height="{max(y(q1) - y(q3), 1):.1f}" fill="{colour}" fill-opacity="0.35" stroke="{colour}"/>'
                f'<line x1="{x + 1:.1f}" x2="{x + box - 1:.1f}" y1="{y(q2):.1f}" y2="{y(q2):.1f}" '
                f'stroke="{colour}" stroke-width="2"/></g>'
            )
    for j, variant in enumerate(present):
        x = left + j * 110
        parts.append(
            f'<rect x="{x}" y="{height - 14}" width="10" height="10" '
            f'fill="{VARIANT_COLOURS.get(variant, "#444")}"/>'
            f'<text x="{x + 14}" y="{height - 5}">{html.escape(variant)}</text>'
        )
    parts.append("</svg>")
    return f'<div class="plot"><h3>{html.escape(title)}</h3>' + "".join(parts) + "</div>"
