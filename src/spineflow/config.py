"""Configuration: repository defaults merged under the user's values, checked by schema.

``config/config.yaml`` is the only home of defaults: :func:`workflow_config` lays the
user's config over it once (the only merge), and the package resolves what it needs from
that one dict. :func:`default_config` is the same file on its own, for code run outside
the workflow (benchmarks, tests).
"""

from __future__ import annotations

import copy
import functools
import math
import os
from pathlib import Path

import jsonschema
import yaml


class ConfigError(ValueError):
    """The configuration has an unknown key or a bad value; the message says which."""


def deep_merge(defaults: dict, override: dict | None) -> dict:
    """``defaults`` with ``override`` laid over it, nested dicts merged key by key."""
    merged = copy.deepcopy(defaults)
    for key, value in (override or {}).items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def load_yaml(path: str | os.PathLike) -> dict:
    with open(path) as stream:
        return yaml.safe_load(stream) or {}


REPOSITORY = Path(__file__).resolve().parents[2]
DEFAULTS_PATH = REPOSITORY / "config" / "config.yaml"
SCHEMA_PATH = REPOSITORY / "workflow" / "schemas" / "config.schema.yaml"


@functools.cache
def _defaults() -> dict:
    return load_yaml(DEFAULTS_PATH)


def default_config() -> dict:
    """A fresh copy of the repository's ``config/config.yaml`` (every default)."""
    return copy.deepcopy(_defaults())


def section_schemas() -> dict[str, dict]:
    """JSON schemas of the sections whose shape the package defines."""
    from .discs.conforming import DISC_CONFIG_SCHEMA
    from .levels import level_table_schema
    from .smoothing.params import SMOOTHING_SCHEMA

    return {
        "smoothing": SMOOTHING_SCHEMA,
        "discs": DISC_CONFIG_SCHEMA,
        "contact_threshold_mm": level_table_schema({"type": "number", "exclusiveMinimum": 0}),
    }


def non_finite_numbers(value, where: str = "") -> list[str]:
    """Key paths (``a.b.0.c``) of every NaN or infinite number in a nested config value.

    JSON schema's ``type: number`` and its bounds let YAML's ``.nan`` through (every
    comparison with NaN is false), so every number is checked here."""
    if isinstance(value, float) and not math.isfinite(value):
        return [where or "(top level)"]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in non_finite_numbers(v, _join(where, k))]
    if isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in non_finite_numbers(v, _join(where, i))]
    return []


def _join(where: str, key) -> str:
    return f"{where}.{key}" if where else str(key)


def validate_config(config: dict, schema_path: str | os.PathLike) -> None:
    """Raise :class:`ConfigError` naming every offending key path and its problem.

    The schema file describes the top level; the package's own schemas describe the
    smoothing and disc sections, and every vertebra label's parameters must resolve.
    """
    from .discs.conforming import DiscParams
    from .smoothing.params import resolve_vertebra_params
    from .qc.table import THRESHOLDS_SCHEMA, check_thresholds

    schema = load_yaml(schema_path)
    schema["properties"].update(section_schemas())
    schema["properties"]["qc"]["properties"]["thresholds"] = THRESHOLDS_SCHEMA
    validator = jsonschema.Draft202012Validator(schema)
    problems = [
        f"config {where}: must be a finite number, got {_value_at(config, where)}"
        for where in non_finite_numbers(config)
    ]
    non_finite = set(non_finite_numbers(config))
    for error in sorted(validator.iter_errors(config), key=lambda e: [str(p) for p in e.absolute_path]):
        where = ".".join(str(p) for p in error.absolute_path) or "(top level)"
        if where in non_finite:
            continue  # already reported (not finite, or another problem of the same key)
        non_finite.add(where)
        if error.context:  # oneOf / anyOf: the alternative that came closest says more
            error = min(error.context, key=lambda e: (e.validator == "type", -len(e.path)))
        problems.append(f"config {where}: {error.message}")
    if not problems:  # the schema's own messages name the key; these need a valid shape
        semantic_checks = [
            (
                "smoothing",
                lambda: [
                    resolve_vertebra_params(config, label, preset)
                    for label in range(1, 29)
                    for preset in (None, "conventional")
                ],
            ),
            ("discs", lambda: DiscParams.from_config(config)),
            ("qc.thresholds", lambda: check_thresholds(config["qc"]["thresholds"])),
        ]
        for where, check in semantic_checks:
            try:
                check()
            except (ValueError, TypeError, KeyError) as error:
                problems.append(f"config {where}: {error}")
    if len(problems) == 1:
        raise ConfigError(f"invalid configuration: {problems[0]}")
    if problems:
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(problems))


def _value_at(config, where: str):
    value = config
    for key in where.split("."):
        value = value[int(key)] if isinstance(value, (list, tuple)) else value[key]
    return value


def workflow_config(user_config: dict, repository: str | os.PathLike) -> dict:
    """The repository's ``config/config.yaml`` with ``user_config`` over it, validated."""
    repository = Path(repository)
    merged = deep_merge(load_yaml(repository / "config" / "config.yaml"), user_config)
    validate_config(merged, repository / "workflow" / "schemas" / "config.schema.yaml")
    return merged
