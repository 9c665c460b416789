"""Per-level smoothing parameters: the paper's Table 2, presets, overrides, validation."""

import copy

import jsonschema
import pytest

from spineflow.config import deep_merge, default_config
from spineflow.smoothing.params import SMOOTHING_SCHEMA, VertebraParams, resolve_vertebra_params

DEFAULT_CONFIG = default_config()["smoothing"]


def as_config(smoothing: dict, contact_threshold_mm: list | None = None) -> dict:
    """The workflow config with ``smoothing`` (and a contact table) laid over the
    repository defaults, as :func:`spineflow.config.workflow_config` does."""
    user = {"smoothing": smoothing}
    if contact_threshold_mm is not None:
        user["contact_threshold_mm"] = contact_threshold_mm
    return deep_merge(default_config(), user)


def table2(label: int) -> dict:
    """The paper's Table 2, written out label by label (labels 5-23)."""
    threshold = 0.6 if label <= 7 else 0.7 if label <= 16 else 0.8
    taubin = (0.5, -0.53) if label <= 14 else (0.6, -0.63)
    endplate = 0.15 if 16 <= label <= 21 else 0.2
    return {
        "contact_threshold_mm": threshold,
        "taubin_lambda": taubin[0],
        "taubin_mu": taubin[1],
        "taubin_iterations": 30,
        "endplate_lambda": endplate,
        "endplate_iterations": 80,
    }


@pytest.mark.parametrize("label", range(5, 24))
def test_paper_preset_is_table_2(label):
    params = resolve_vertebra_params(as_config(DEFAULT_CONFIG), label, preset="paper")
    assert params.method == "selective_laplace"
    assert params.order == "taubin_first"
    for key, value in table2(label).items():
        assert getattr(params, key) == value, key


@pytest.mark.parametrize("label, row", [(1, 5), (4, 5), (24, 23), (26, 23), (28, 23)])
def test_labels_outside_the_table_take_the_nearest_row(label, row):
    params = resolve_vertebra_params(None, label, preset="paper")
    expected = resolve_vertebra_params(None, row, preset="paper")
    assert params.as_dict() | {"label": row} == expected.as_dict()


def test_default_config_selects_the_default_preset_and_is_not_mutated():
    config = default_config()
    before = copy.deepcopy(config)
    params = resolve_vertebra_params(config, 20)
    assert params.preset == "default" and params.method == "bounded_fairing"
    assert params.bound_voxels == 0.5 and params.contact_threshold_mm == 0.8
    assert resolve_vertebra_params(config, 20, "conventional").hc_iterations == 10
    assert resolve_vertebra_params(config, 20, "conventional").contact_threshold_mm is None
    assert config == before


def test_overrides_apply_to_their_label_only():
    section = copy.deepcopy(DEFAULT_CONFIG)
    section["preset"] = "paper"
    section["overrides"] = {
        20: {"bound_voxels": 0.3},
        "21": {"taubin_iterations": 5, "order": "endplate_first"},
    }
    # the contact distance has one table: a one-label row placed first overrides its label
    section = as_config(
        section, [{"labels": [20, 20], "value": 1.1}] + default_config()["contact_threshold_mm"]
    )
    assert resolve_vertebra_params(section, 20).contact_threshold_mm == 1.1
    assert resolve_vertebra_params(section, 20).taubin_iterations == 30
    assert resolve_vertebra_params(section, 21).taubin_iterations == 5
    assert resolve_vertebra_params(section, 21).order == "endplate_first"
    assert resolve_vertebra_params(section, 22).contact_threshold_mm == 0.8
    # bound_voxels belongs to bounded_fairing: it applies there, not to the paper preset
    assert resolve_vertebra_params(section, 20, "default").bound_voxels == 0.3
    assert resolve_vertebra_params(section, 20).bound_voxels is None


def test_preset_values_can_be_scalars_or_level_tables():
    section = as_config(
        {"preset": "paper", "overrides": {}, "presets": {"paper": {"taubin_iterations": 12}}},
        [{"labels": [1, 10], "value": 0.4}, {"labels": [11, 28], "value": 0.9}],
    )
    assert resolve_vertebra_params(section, 3).contact_threshold_mm == 0.4
    assert resolve_vertebra_params(section, 11).contact_threshold_mm == 0.9
    assert resolve_vertebra_params(section, 11).taubin_iterations == 12
    assert resolve_vertebra_params(section, 11).endplate_iterations == 80  # preset default kept


@pytest.mark.parametrize(
    "change, message",
    [
        ({"preset": "nope"}, "unknown preset"),
        ({"colour": 1}, "unknown key"),
        ({"contact_threshold_mm": [{"labels": [1, 28], "value": -0.1}]}, "must be > 0"),
        ({"presets": {"paper": {"contact_threshold_mm": 0.5}}}, "do not apply"),
        ({"preset": "default", "presets": {"default": {"normals_taubin_mu": -0.4}}}, "mu < -lambda"),
        (
            {"preset": "default", "presets": {"default": {"solver_max_iterations": -1}}},
            "non-negative integer",
        ),
        ({"presets": {"paper": {"taubin_mu": -0.4}}}, "mu < -lambda"),
        ({"presets": {"paper": {"taubin_lambda": 1.5}}}, r"\(0, 1\]"),
        ({"presets": {"paper": {"taubin_iterations": 2.5}}}, "non-negative integer"),
        ({"presets": {"paper": {"endplate_iterations": True}}}, "non-negative integer"),
        ({"presets": {"paper": {"order": "sideways"}}}, "order must be one of"),
        ({"presets": {"paper": {"method": "magic"}}}, "unknown method"),
        ({"preset": "default", "presets": {"default": {"volume_tolerance": 1.0}}}, r"\[0, 1\)"),
        ({"preset": "default", "presets": {"default": {"bound_voxels": 0}}}, r"\(0, 1\]"),
        ({"presets": {"paper": {"hc_iterations": 3}}}, "do not apply"),
        ({"presets": {"paper": {"taubin_mu": [{"labels": [9, 5], "value": -0.6}]}}}, "first <= last"),
        ({"presets": {"paper": {"taubin_mu": [{"labels": [5, 9]}]}}}, "level row"),
        ({"overrides": {"L1": {"taubin_iterations": 3}}}, "not a vertebra label"),
        ({"overrides": {20: {"lambda": 3}}}, "unknown parameter"),
    ],
)
def test_bad_values_raise_clear_errors(change, message):
    change = dict(change)
    table = change.pop("contact_threshold_mm", None)
    section = {"preset": "paper", "presets": {}, "overrides": {}}
    section.update(change)
    with pytest.raises(ValueError, match=message):
        resolve_vertebra_params(as_config(section, table), 20)


def test_schema_accepts_the_defaults_and_rejects_bad_values():
    jsonschema.Draft202012Validator.check_schema(SMOOTHING_SCHEMA)
    jsonschema.validate(DEFAULT_CONFIG, SMOOTHING_SCHEMA)
    bad = copy.deepcopy(DEFAULT_CONFIG)
    bad["presets"]["paper"]["taubin_iterations"] = -1
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, SMOOTHING_SCHEMA)
    bad = copy.deepcopy(DEFAULT_CONFIG)
    bad["overrides"] = {"20": {"unknown_parameter": 1}}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, SMOOTHING_SCHEMA)


def test_params_are_frozen():
    params = resolve_vertebra_params(None, 20)
    assert isinstance(params, VertebraParams)
    with pytest.raises(AttributeError):
        params.bound_voxels = 0.1
