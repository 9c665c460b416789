"""Command line: ``spineflow demo-cohort DIR`` writes the demo cohort (real + synthetic)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from .testing.phantom import write_demo_phantoms

REPO = Path(__file__).resolve().parents[2]
REAL_SAMPLES = REPO / "tests" / "data" / "real"
DEMO_REAL = [
    ("tptbox-mri", "tptbox_mri/sub-mri_seg-vert_label-6_msk.nii.gz", "spineps", ""),
    ("tptbox-ct", "tptbox_ct/sub-ct_seg-vert_label-22_msk.nii.gz", "spineps", ""),
    (
        "totalseg-ct",
        "totalseg_ct/example_ct_totalseg.nii.gz",
        "totalsegmentator",
        "totalseg_ct/example_ct_totalseg_vertebrae_body.nii.gz",
    ),
    ("verse004", "verse/sub-verse004_seg-vert_msk.nii.gz", "verse", ""),
    ("verse014", "verse/sub-verse014_seg-vert_msk.nii.gz", "verse", ""),
]


def write_demo_cohort(folder: Path, synthetic: int = 3) -> Path:
    """Write ``samples.tsv`` and ``config.yaml`` for the demo cohort into ``folder``.

    The cohort is the bundled real samples (see tests/data/real/README.md for their
    provenance and licences) plus synthetic spines from :mod:`spineflow.testing.phantom`, written
    to ``folder/synthetic/{subject}/labels.nii.gz``. Returns the config path.
    """
    folder.mkdir(parents=True, exist_ok=True)
    rows = ["subject\tsegmentation\tscheme\tdiscs"]
    for subject, segmentation, scheme, discs in DEMO_REAL:
        rows.append(
            "\t".join(
                [
                    subject,
                    str(REAL_SAMPLES / segmentation),
                    scheme,
                    str(REAL_SAMPLES / discs) if discs else "",
                ]
            )
        )
    for subject, labels in write_demo_phantoms(folder / "synthetic", n=synthetic) if synthetic else []:
        rows.append("\t".join([subject, str(labels.resolve()), "spineps", ""]))
    (folder / "samples.tsv").write_text("\n".join(rows) + "\n")
    config = folder / "config.yaml"
    config.write_text(yaml.safe_dump({"samples": "samples.tsv"}))
    return config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="spineflow")
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo-cohort", help="write the demo cohort's sheet and config")
    demo.add_argument("folder", type=Path)
    demo.add_argument("--synthetic", type=int, default=3, help="synthetic spines (0-3)")
    arguments = parser.parse_args(argv)
    if arguments.command == "demo-cohort":
        print(write_demo_cohort(arguments.folder, arguments.synthetic))
    return 0


if __name__ == "__main__":
    sys.exit(main())
