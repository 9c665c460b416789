import json
from pathlib import Path

import numpy as np
import pytest

from spineflow.config import ConfigError, deep_merge, workflow_config
from spineflow.io.ply import SurfaceMesh, read_ply, write_ply
from spineflow.io.samples import SampleSheetError, read_sample_sheet
from spineflow.stage import atomic_folder, read_manifest

REPO = Path(__file__).resolve().parents[1]


def test_sample_sheet_rows_checked_one_by_one(tmp_path):
    sheet = tmp_path / "sheets" / "cohort.tsv"
    sheet.parent.mkdir()
    sheet.write_text(
        "subject\tsegmentation\tscheme\tdiscs\n"
        "a\tdata/a.nii.gz\t\t\n"
        "b\t/abs/b.nii.gz\ttotalsegmentator\tdata/b_body.nii.gz\n"
        "dup\tx.nii.gz\t\t\n"
        "dup\ty.nii.gz\t\t\n"
        "../up\tx.nii.gz\t\t\n"
        "with space\tx.nii.gz\t\t\n"
        "<b>html</b>\tx.nii.gz\t\t\n"
        "a/b\tx.nii.gz\t\t\n"
        "c\tx.nii.gz\tnifty\t\n"
    )
    samples, rejected = read_sample_sheet(sheet)
    assert [s.subject for s in samples] == ["a", "b"]
    assert samples[0].segmentation == str(sheet.parent.resolve() / "data/a.nii.gz")
    assert samples[0].scheme == "spineps" and samples[0].discs is None
    assert samples[1].segmentation == "/abs/b.nii.gz"
    assert samples[1].discs == str(sheet.parent.resolve() / "data/b_body.nii.gz")
    reasons = {r.subject: r.reason for r in rejected}
    assert set(reasons) == {"dup", "../up", "with space", "<b>html</b>", "a/b", "c"}
    assert "2 times" in reasons["dup"] and "'..'" in reasons["../up"]
    assert "unknown scheme 'nifty'" in reasons["c"]


def test_sample_sheet_errors(tmp_path):
    with pytest.raises(SampleSheetError, match="does not exist"):
        read_sample_sheet(tmp_path / "none.tsv")
    bad = tmp_path / "bad.tsv"
    bad.write_text("id\tpath\nx\ty\n")
    with pytest.raises(SampleSheetError, match="lacks column"):
        read_sample_sheet(bad)


def test_config_defaults_and_validation():
    config = workflow_config({"samples": "s.tsv", "meshing": {"min_structure_voxels": 10}}, REPO)
    assert config["samples"] == "s.tsv"
    assert config["meshing"] == {
        "min_fragment_fraction": 0.05,
        "min_structure_voxels": 10,
        "fill_cavities": True,
        "conform_disc_contacts": True,
    }
    with pytest.raises(ConfigError, match="meshing.min_fragment_fraction"):
        workflow_config({"samples": "s.tsv", "meshing": {"min_fragment_fraction": 2}}, REPO)
    assert deep_merge({"a": {"b": 1, "c": 2}}, {"a": {"c": 3}}) == {"a": {"b": 1, "c": 3}}


def test_ply_round_trip_keeps_bits_and_properties(tmp_path):
    rng = np.random.default_rng(0)
    mesh = SurfaceMesh(
        rng.normal(size=(10, 3)) * 100,
        rng.integers(0, 10, (7, 3)),
        {"endplate": rng.random(10) > 0.5, "outside_label": rng.integers(0, 200, 10)},
    )
    write_ply(tmp_path / "m.ply", mesh)
    back = read_ply(tmp_path / "m.ply")
    assert np.array_equal(back.vertices, mesh.vertices) and np.array_equal(back.faces, mesh.faces)
    assert np.array_equal(back.vertex_data["endplate"] != 0, mesh.vertex_data["endplate"])
    assert np.array_equal(back.vertex_data["outside_label"], mesh.vertex_data["outside_label"])
    assert list(tmp_path.iterdir()) == [tmp_path / "m.ply"]


def test_atomic_folder_leaves_nothing_on_failure(tmp_path):
    final = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_folder(final) as folder:
            (folder / "half.ply").write_text("x")
            raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []
    with atomic_folder(final) as folder:
        (folder / "manifest.json").write_text(json.dumps({"status": "ok"}))
    assert read_manifest(final)["status"] == "ok"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_demo_cohort_sheet_is_complete(tmp_path):
    from spineflow.cli import DEMO_REAL, write_demo_cohort
    from spineflow.io.labels import load_label_map

    config = write_demo_cohort(tmp_path, synthetic=1)
    samples, rejected = read_sample_sheet(tmp_path / "samples.tsv")
    assert rejected == []
    assert len(samples) == len(DEMO_REAL) + 1
    for sample in samples:
        label_map = load_label_map(sample.segmentation, sample.scheme, sample.discs, subject=sample.subject)
        assert label_map.structure_labels()
    synthetic = load_label_map(samples[-1].segmentation)
    assert any(label > 100 for label in synthetic.structure_labels())  # discs between vertebrae
    assert "samples: samples.tsv" in config.read_text()


def test_config_yaml_is_the_only_home_of_defaults(tmp_path):
    """A user's partial preset is completed from config/config.yaml by the one merge; a key
    missing from the merged config is an error naming it, not a hidden package default."""
    config = workflow_config(
        {"samples": "s.tsv", "smoothing": {"presets": {"paper": {"taubin_iterations": 20}}}}, REPO
    )
    assert config["smoothing"]["presets"]["paper"]["taubin_iterations"] == 20
    assert config["smoothing"]["presets"]["paper"]["endplate_iterations"] == 80
    from spineflow.config import default_config, validate_config
    from spineflow.discs.conforming import DiscParams
    from spineflow.smoothing.params import resolve_vertebra_params

    for section, preset, key in (
        ("smoothing", "default", "data_weight"),
        ("smoothing", "conventional", "hc_iterations"),
        ("discs", "default", "iterations"),
    ):
        broken = default_config()
        del broken[section]["presets"][preset][key]
        with pytest.raises(ConfigError, match=key):
            validate_config(broken, REPO / "workflow" / "schemas" / "config.schema.yaml")
    broken = default_config()
    del broken["contact_threshold_mm"]
    with pytest.raises(ConfigError, match="contact_threshold_mm"):
        validate_config(broken, REPO / "workflow" / "schemas" / "config.schema.yaml")
    with pytest.raises(ValueError, match="contact_threshold_mm"):
        resolve_vertebra_params(broken, 20)
    with pytest.raises(KeyError):
        DiscParams.from_config(broken)
