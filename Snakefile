# spineflow: spine segmentations -> selectively smoothed vertebra and disc meshes -> QC report.
#   snakemake -s <repo>/Snakefile --directory <dir> --configfile <dir>/config.yaml --cores N
from snakemake.utils import min_version

min_version("9.0")


include: "workflow/rules/common.smk"
include: "workflow/rules/mesh.smk"


rule all:
    input:
        expand(f"{RESULTS}/{{subject}}/meshes/raw", subject=SUBJECTS),
    default_target: True
