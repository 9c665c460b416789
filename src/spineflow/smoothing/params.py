"""Per-level vertebra smoothing parameters: presets, per-label overrides, validation.

The ``smoothing:`` section of the workflow config holds the name of the preset to
use, every preset's parameters and per-label overrides; their values live in
``config/config.yaml`` only. A preset parameter is either one value for every label or
a level table (:mod:`spineflow.levels`). The endplate contact distance is the config's
one ``contact_threshold_mm`` table. :func:`resolve_vertebra_params` turns the config into
one :class:`VertebraParams` per label.

Presets
-------
``paper``
    The paper's Approach 3c, Table 2: uniform Taubin on the whole vertebra, then a
    uniform Laplace on the endplate contact vertices only (all others held exactly),
    contact = vertebra vertices within the level's threshold of an adjacent disc.
``default``
    Bounded fairing (see :mod:`spineflow.smoothing.vertebra`): every vertex moves only along
    its marching-cubes edge, at most ``bound_voxels`` of a voxel, each surface part
    (facing a disc, facing background, the rim line) faired only with neighbours of
    its own kind, ``data_weight`` pulling toward the raw position, the walls' volume
    change held within ``volume_tolerance``; then ``relax_iterations`` steps of
    feature-aware tangential relaxation for FE-grade triangles
    (:mod:`spineflow.smoothing.relaxation`). Closest to the ground truth on the
    synthetic phantoms' endplates of all methods measured (benchmarks/fidelity.py).
``conventional``
    The paper's comparison: 10 iterations of HC Laplace on the whole vertebra.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..levels import contact_threshold_mm, level_table_schema, level_value

METHODS = ("selective_laplace", "bounded_fairing", "hc_laplace")
MAX_ITERATIONS = 10000  # upper bound of every iteration / pass count
ORDERS = ("taubin_first", "endplate_first")
# units of the disc-facing patch's pull toward raw along the patch axis (bounded_fairing)
PATCH_DATA_UNITS = ("mm", "voxel")
# methods that select the endplate contact vertices (the table is config's contact_threshold_mm)
CONTACT_METHODS = ("selective_laplace", "bounded_fairing")

# Parameters of each method: name -> (kind, description). Kinds are checked by _check.
_METHOD_PARAMETERS: dict[str, dict[str, tuple[str, str]]] = {
    "selective_laplace": {
        "order": ("order", "'taubin_first' (whole vertebra, then endplate) or 'endplate_first'"),
        "taubin_lambda": ("unit", "Taubin shrink factor, 0 < lambda <= 1"),
        "taubin_mu": ("negative", "Taubin inflate factor, mu < -lambda"),
        "taubin_iterations": ("count", "Taubin iterations (each a lambda and a mu step)"),
        "endplate_lambda": ("unit", "endplate Laplace factor, 0 < lambda <= 1"),
        "endplate_iterations": ("count", "endplate Laplace iterations"),
    },
    "bounded_fairing": {
        "bound_voxels": ("unit", "largest move along the marching-cubes edge, in voxels"),
        "rim_weight": ("nonnegative", "weight of the rim-line fairing terms"),
        "data_weight": (
            "nonnegative",
            "weight of staying near the raw position (keeps the curvature the voxels show)",
        ),
        "patch_data_units": (
            "patch_data_units",
            "'voxel': the disc-facing patch's pull toward raw counts moves along the patch axis in"
            " fractions of the finest voxel spacing (thick slices across the endplate level their"
            " steps); 'mm': in mm, as everywhere else",
        ),
        "fairing_passes": (
            "positive_count",
            "fairing solves (at least 1); each further one takes "
            "the endplate normals from the previous result",
        ),
        "volume_tolerance": ("fraction", "largest volume change of the walls, fraction of the raw volume"),
        "normals_taubin_lambda": (
            "unit",
            "Taubin shrink factor of the copy whose normals the first pass uses on the disc-facing patch",
        ),
        "normals_taubin_mu": ("negative", "Taubin inflate factor of that copy, mu < -lambda"),
        "normals_taubin_iterations": ("count", "Taubin iterations of that copy"),
        "normals_pass_tolerance_voxels": (
            "positive",
            "solver stop of every pass but the last (largest move in one iteration, voxels)",
        ),
        "solver_tolerance_voxels": (
            "positive",
            "solver stop of the last pass (largest move in one iteration, voxels)",
        ),
        "solver_max_iterations": ("count", "iteration limit of each fairing solve"),
        "flip_repair_area_ratio": (
            "fraction",
            "a face whose area seen along its raw normal fell below this fraction is pulled back toward raw",
        ),
        "flip_repair_rounds": ("count", "halving rounds of that repair before resetting to raw"),
        "relax_iterations": (
            "count",
            "tangential relaxation steps on the faired surface (the triangle-quality step; 0: off)",
        ),
        "relax_step": ("unit", "fraction of the step to the area-weighted centroid per relaxation iteration"),
        "relax_feature_angle_deg": (
            "angle",
            "surface sides meeting at more than this angle (degrees) make a ridge the relaxation keeps",
        ),
        "relax_guard_angle_deg": (
            "angle",
            "no relaxation move may lower a vertex's smallest "
            "face angle below this (or below what it was), "
            "degrees",
        ),
        "relax_rescue_iterations": (
            "count",
            "rescue steps after the relaxation: the corners of faces still poor move in their tangent plane",
        ),
        "relax_rescue_angle_deg": (
            "angle",
            "faces with a smaller angle (degrees) than this, or turned over, are rescued; those still"
            " below it after the rescue steps are searched for",
        ),
        "relax_rescue_angle_max_deg": (
            "angle",
            "the rescue angle rises to the raw mesh's smallest triangle angle, up to this (degrees)",
        ),
        "relax_needle_angle_deg": (
            "needle_angle",
            "after the quality step, the corners of triangles still below this angle (degrees,"
            " [0, 60); 0: off), turned over or folded flat, move along the faired surface (then"
            " within the bound about raw) to widen their fans; only corners no disc shares or"
            " inner vertices of a disc-facing patch",
        ),
    },
    "hc_laplace": {
        "hc_iterations": ("count", "HC Laplace iterations (MeshLab's filter)"),
    },
}
PARAMETER_NAMES = tuple(sorted({name for table in _METHOD_PARAMETERS.values() for name in table}))


@dataclass(frozen=True)
class VertebraParams:
    """Resolved smoothing parameters of one vertebra.

    Only the fields of ``method`` are set; the others are None.

    Attributes
    ----------
    label : vertebra label the values were resolved for.
    preset : preset name.
    method : one of :data:`METHODS`.
    order : pass order of ``selective_laplace``, one of :data:`ORDERS`.
    contact_threshold_mm : endplate contact selection distance to the adjacent disc(s), mm
        (config ``contact_threshold_mm``; set for the methods of :data:`CONTACT_METHODS`).
    taubin_lambda, taubin_mu, taubin_iterations : uniform Taubin on the whole vertebra.
    endplate_lambda, endplate_iterations : uniform Laplace on the contact vertices only.
    bound_voxels : ``bounded_fairing``: largest move along a vertex's voxel edge, voxels.
    rim_weight : ``bounded_fairing``: weight of the rim-line fairing rows.
    data_weight : ``bounded_fairing``: weight of the distance to the raw position.
    patch_data_units : ``bounded_fairing``: 'voxel' or 'mm', see
        :func:`spineflow.smoothing.vertebra.patch_data_weights`.
    fairing_passes : ``bounded_fairing``: solves, normals re-estimated between them.
    volume_tolerance : ``bounded_fairing``: largest wall volume change, fraction of raw.
    normals_taubin_lambda, normals_taubin_mu, normals_taubin_iterations : ``bounded_fairing``:
        Taubin of the copy whose normals the first pass fairs the disc-facing patch along.
    normals_pass_tolerance_voxels, solver_tolerance_voxels, solver_max_iterations :
        ``bounded_fairing``: stop of the passes before the last, of the last, iteration cap.
    flip_repair_area_ratio, flip_repair_rounds : ``bounded_fairing``: the final flip repair.
    relax_iterations, relax_step, relax_feature_angle_deg, relax_guard_angle_deg,
    relax_rescue_iterations, relax_rescue_angle_deg, relax_rescue_angle_max_deg :
        ``bounded_fairing``: the tangential
        relaxation after fairing (:class:`spineflow.smoothing.relaxation.RelaxParams`).
    relax_needle_angle_deg : ``bounded_fairing``: after the relaxation, triangles below this
        angle (degrees; 0: off), turned over or folded flat, are widened by moving their
        corners that no disc shares (or that are inner vertices of a disc-facing patch) along
        the faired surface, then within ``bound_voxels`` of raw
        (:func:`spineflow.smoothing.fan_search.widen_needles`).
    hc_iterations : ``hc_laplace``: iterations.
    """

    label: int
    preset: str
    method: str
    order: str | None = None
    contact_threshold_mm: float | None = None
    taubin_lambda: float | None = None
    taubin_mu: float | None = None
    taubin_iterations: int | None = None
    endplate_lambda: float | None = None
    endplate_iterations: int | None = None
    bound_voxels: float | None = None
    rim_weight: float | None = None
    data_weight: float | None = None
    patch_data_units: str | None = None
    fairing_passes: int | None = None
    volume_tolerance: float | None = None
    normals_taubin_lambda: float | None = None
    normals_taubin_mu: float | None = None
    normals_taubin_iterations: int | None = None
    normals_pass_tolerance_voxels: float | None = None
    solver_tolerance_voxels: float | None = None
    solver_max_iterations: int | None = None
    flip_repair_area_ratio: float | None = None
    flip_repair_rounds: int | None = None
    relax_iterations: int | None = None
    relax_step: float | None = None
    relax_feature_angle_deg: float | None = None
    relax_guard_angle_deg: float | None = None
    relax_rescue_iterations: int | None = None
    relax_rescue_angle_deg: float | None = None
    relax_rescue_angle_max_deg: float | None = None
    relax_needle_angle_deg: float | None = None
    hc_iterations: int | None = None

    def as_dict(self) -> dict[str, Any]:
        """The set fields as a plain dict (for QC records)."""
        return {name: value for name, value in self.__dict__.items() if value is not None}


def _check(kind: str, value: Any, where: str) -> Any:
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == "method":
        if value not in METHODS:
            raise ValueError(f"{where}: unknown method {value!r} (known: {', '.join(METHODS)})")
        return value
    if kind == "order":
        if value not in ORDERS:
            raise ValueError(f"{where}: order must be one of {', '.join(ORDERS)}, got {value!r}")
        return value
    if kind == "patch_data_units":
        if value not in PATCH_DATA_UNITS:
            raise ValueError(f"{where}: must be one of {', '.join(PATCH_DATA_UNITS)}, got {value!r}")
        return value
    if kind in ("count", "positive_count"):
        low = 1 if kind == "positive_count" else 0
        if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= MAX_ITERATIONS:
            what = "positive" if low else "non-negative"
            raise ValueError(f"{where}: must be a {what} integer (at most {MAX_ITERATIONS}), got {value!r}")
        return int(value)
    if not is_number or not math.isfinite(value):
        raise ValueError(f"{where}: must be a finite number, got {value!r}")
    value = float(value)
    if kind == "positive" and not value > 0:
        raise ValueError(f"{where}: must be > 0, got {value}")
    if kind == "nonnegative" and not value >= 0:
        raise ValueError(f"{where}: must be >= 0, got {value}")
    if kind == "fraction" and not 0 <= value < 1:
        raise ValueError(f"{where}: must be in [0, 1), got {value}")
    if kind == "unit" and not 0 < value <= 1:
        raise ValueError(f"{where}: must be in (0, 1], got {value}")
    if kind == "angle" and not 0 < value < 180:
        raise ValueError(f"{where}: must be in (0, 180) degrees, got {value}")
    if kind == "needle_angle" and not 0 <= value < 60:
        raise ValueError(f"{where}: must be in [0, 60) degrees, got {value}")
    if kind == "negative" and not value < 0:
        raise ValueError(f"{where}: must be < 0, got {value}")
    return value


def _label_overrides(overrides: Mapping, label: int) -> Mapping:
    if not isinstance(overrides, Mapping):
        raise ValueError(
            f"smoothing.overrides must be a mapping label -> parameters, got {type(overrides).__name__}"
        )
    found: Mapping = {}
    for key, values in overrides.items():
        try:
            key_label = int(key)
        except (TypeError, ValueError):
            raise ValueError(f"smoothing.overrides: key {key!r} is not a vertebra label") from None
        if not isinstance(values, Mapping):
            raise ValueError(f"smoothing.overrides.{key}: must be a mapping of parameters")
        unknown = set(values) - set(PARAMETER_NAMES)
        if unknown:
            raise ValueError(
                f"smoothing.overrides.{key}: unknown parameter(s) {sorted(unknown)} "
                f"(known: {', '.join(PARAMETER_NAMES)}; the method is set per preset)"
            )
        if key_label == label:
            found = values
    return found


def resolve_vertebra_params(config: Mapping | None, label: int, preset: str | None = None) -> VertebraParams:
    """Parameters of vertebra ``label`` from the workflow config.

    Reads the ``smoothing:`` section (preset, presets, per-label overrides) and, for the
    methods of :data:`CONTACT_METHODS`, the ``contact_threshold_mm`` level table. Nothing
    is merged here: the workflow config (``config/config.yaml`` with the user's values
    laid over it, :func:`spineflow.config.workflow_config`) holds every value. Per-label
    overrides replace the preset's value of every parameter the preset's method uses;
    override names another method uses are ignored for this preset.

    Parameters
    ----------
    config : the workflow config (at least its ``smoothing`` and ``contact_threshold_mm``
        keys); None means the repository defaults (:func:`spineflow.config.default_config`).
    label : vertebra label (1-28, or an instance number).
    preset : preset to resolve instead of ``smoothing.preset`` (e.g. ``'conventional'`` for
        the baseline meshes).

    Raises
    ------
    ValueError
        Unknown preset, method, order or key; a missing or surplus parameter; a value of the
        wrong type or range (e.g. a negative threshold, mu >= -lambda); a malformed table.
    """
    if config is None:
        from ..config import default_config

        config = default_config()
    section = config.get("smoothing")
    if not isinstance(section, Mapping):
        raise ValueError(f"smoothing section must be a mapping, got {type(section).__name__}")
    unknown = set(section) - set(SMOOTHING_SCHEMA["properties"])
    if unknown:
        raise ValueError(
            f"smoothing: unknown key(s) {sorted(unknown)} "
            f"(known: {', '.join(SMOOTHING_SCHEMA['properties'])})"
        )
    name = preset if preset is not None else section.get("preset")
    presets = section.get("presets", {})
    if not isinstance(presets, Mapping):
        raise ValueError("smoothing.presets must be a mapping name -> parameters")
    if name not in presets:
        raise ValueError(f"smoothing: unknown preset {name!r} (known: {', '.join(sorted(presets))})")
    given = presets[name]
    if not isinstance(given, Mapping):
        raise ValueError(f"smoothing.presets.{name} must be a mapping of parameters")
    values = dict(given)
    where = f"smoothing.presets.{name}"
    if "method" not in values:
        raise ValueError(f"{where}: no method given (one of {', '.join(METHODS)})")
    method = _check("method", values["method"], f"{where}.method")
    allowed = _METHOD_PARAMETERS[method]
    override = _label_overrides(section.get("overrides", {}), label)
    values.update({key: value for key, value in override.items() if key in allowed})
    extra = set(values) - set(allowed) - {"method"}
    if extra:
        raise ValueError(
            f"{where}: parameter(s) {sorted(extra)} do not apply to method "
            f"{method!r} (it takes: {', '.join(sorted(allowed))})"
        )
    missing = set(allowed) - set(values)
    if missing:
        raise ValueError(f"{where}: missing parameter(s) {sorted(missing)} for method {method!r}")
    resolved: dict[str, Any] = {}
    for key, (kind, _) in allowed.items():
        source = "overrides" if key in override else where
        value = level_value(values[key], label, f"{source}.{key}")
        resolved[key] = _check(kind, value, f"{source}.{key} (label {label})")
    for prefix in ("", "normals_"):
        lamb, mu = resolved.get(f"{prefix}taubin_lambda"), resolved.get(f"{prefix}taubin_mu")
        if lamb is not None and not mu < -lamb:
            raise ValueError(
                f"{where}: Taubin needs mu < -lambda (label {label}: "
                f"{prefix}taubin_lambda {lamb}, {prefix}taubin_mu {mu})"
            )
    max_rescue = resolved.get("relax_rescue_angle_max_deg")
    if max_rescue is not None and max_rescue < resolved["relax_rescue_angle_deg"]:
        raise ValueError(
            f"{where}: relaxation rescue angle max must be at least the rescue angle (label {label}: "
            f"relax_rescue_angle_deg {resolved['relax_rescue_angle_deg']}, "
            f"relax_rescue_angle_max_deg {max_rescue})"
        )
    if method in CONTACT_METHODS:
        if "contact_threshold_mm" not in config:
            raise ValueError("config has no contact_threshold_mm table")
        resolved["contact_threshold_mm"] = contact_threshold_mm(config["contact_threshold_mm"], label)
    return VertebraParams(label=int(label), preset=str(name), **resolved, method=method)


def _value_schema(kind: str) -> dict[str, Any]:
    scalar: dict[str, Any] = {
        "method": {"enum": list(METHODS)},
        "order": {"enum": list(ORDERS)},
        "patch_data_units": {"enum": list(PATCH_DATA_UNITS)},
        "count": {"type": "integer", "minimum": 0, "maximum": MAX_ITERATIONS},
        "positive_count": {"type": "integer", "minimum": 1, "maximum": MAX_ITERATIONS},
        "positive": {"type": "number", "exclusiveMinimum": 0},
        "nonnegative": {"type": "number", "minimum": 0},
        "unit": {"type": "number", "exclusiveMinimum": 0, "maximum": 1},
        "fraction": {"type": "number", "minimum": 0, "exclusiveMaximum": 1},
        "negative": {"type": "number", "exclusiveMaximum": 0},
        "angle": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 180},
        "needle_angle": {"type": "number", "minimum": 0, "exclusiveMaximum": 60},
    }[kind]
    if kind in ("method", "order", "patch_data_units"):
        return scalar
    return {"oneOf": [scalar, level_table_schema(scalar)]}


def _parameters_schema() -> dict[str, Any]:
    kinds = {"method": "method"}
    descriptions = {"method": "smoothing method"}
    for table in _METHOD_PARAMETERS.values():
        for key, (kind, text) in table.items():
            kinds[key] = kind
            descriptions[key] = text
    return {
        "type": "object",
        "additionalProperties": False,
        "properties": {
            key: {**_value_schema(kind), "description": descriptions[key]}
            for key, kind in sorted(kinds.items())
        },
    }


SMOOTHING_SCHEMA: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "description": "vertebra smoothing: preset to use, the presets, per-label overrides",
    "properties": {
        "preset": {"type": "string", "minLength": 1},
        "presets": {"type": "object", "additionalProperties": _parameters_schema()},
        "overrides": {
            "type": "object",
            "propertyNames": {"pattern": "^[0-9]+$"},
            "additionalProperties": _parameters_schema(),
        },
    },
    "required": ["preset", "presets", "overrides"],
}
