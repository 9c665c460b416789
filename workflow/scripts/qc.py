from spineflow.pipeline import run_qc_stage
from spineflow.workflow_support import logged

with logged(snakemake.log[0]):
    run_qc_stage(snakemake.wildcards.subject, snakemake.input.raw, snakemake.input.smoothed,
                 snakemake.input.conventional, snakemake.params.qc_folder,
                 snakemake.output.status, snakemake.params.config)
