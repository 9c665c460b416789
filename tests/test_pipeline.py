"""The per-subject stages as plain functions (no Snakemake)."""

import json

from conftest import TOTALSEG, TOTALSEG_DISCS
from spineflow.discs.conforming import read_interface
from spineflow.pipeline import mesh_subject, smooth_subject


def test_every_disc_shares_nodes_with_both_vertebrae_across_t12_l1_and_l5_s1(tmp_path):
    raw = tmp_path / "meshes" / "raw"
    manifest = mesh_subject("ts", TOTALSEG, raw, "totalsegmentator", TOTALSEG_DISCS)
    assert manifest["status"] == "ok"
    smoothed = smooth_subject(
        "ts",
        raw,
        tmp_path / "meshes" / "smoothed",
        tmp_path / "meshes" / "conventional",
        tmp_path / "interfaces",
    )
    assert smoothed["status"] == "ok"
    # no T13 or L6 here: disc 119 lies between T12 (19) and L1 (20), disc 124 between L5 and S1
    expected = {119: (19, 20), 120: (20, 21), 121: (21, 22), 122: (22, 23), 123: (23, 24), 124: (24, 26)}
    for disc, pair in expected.items():
        for vertebra in pair:
            record = read_interface(tmp_path / "interfaces" / f"disc-{disc}_vertebra-{vertebra}.csv")
            assert len(record) > 10, (disc, vertebra)
    vertebra_20 = smoothed["structures"]["vertebra-20"]
    assert vertebra_20["adjacent_disc_names"] == ["disc-119", "disc-120"]
    manifest = json.loads((tmp_path / "meshes" / "smoothed" / "manifest.json").read_text())
    assert manifest["structures"]["disc-119"]["missing"] == []
