from spineflow.pipeline import smooth_subject
from spineflow.stage import run_isolated
from spineflow.workflow_support import failing_job, logged

subject = snakemake.wildcards.subject
outputs = [snakemake.output.smoothed, snakemake.output.conventional, snakemake.output.interfaces]
with logged(snakemake.log[0]), failing_job("smooth", subject):
    run_isolated(
        smooth_subject,
        subject,
        snakemake.input.raw,
        *outputs,
        snakemake.params.config,
        subject=subject,
        stage="smooth",
        folders=outputs,
    )
