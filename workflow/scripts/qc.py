from spineflow.pipeline import run_qc_stage
from spineflow.workflow_support import failing_job, logged

subject = snakemake.wildcards.subject
with logged(snakemake.log[0]), failing_job("qc", subject):
    run_qc_stage(
        subject,
        snakemake.input.raw,
        snakemake.input.smoothed,
        snakemake.input.conventional,
        snakemake.params.qc_folder,
        snakemake.output.status,
        snakemake.params.config,
        fe_folder=snakemake.input.fe[0] if snakemake.input.fe else None,
    )
