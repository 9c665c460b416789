# spineflow: spine segmentations -> selectively smoothed vertebra and disc meshes -> QC report.
#   snakemake -s <repo>/Snakefile --directory <dir> --configfile <dir>/config.yaml --cores N
from snakemake.utils import min_version

min_version("9.0")


include: "workflow/rules/common.smk"
include: "workflow/rules/mesh.smk"
include: "workflow/rules/smooth.smk"
include: "workflow/rules/fe.smk"
include: "workflow/rules/qc.smk"


rule all:
    input:
        config["report"]["html"],
        config["report"]["csv"],
    default_target: True
