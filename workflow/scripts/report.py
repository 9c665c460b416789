from spineflow.pipeline import cohort_report
from spineflow.workflow_support import failing_job, logged

with logged(snakemake.log[0]), failing_job("report"):
    cohort_report(
        snakemake.params.subjects,
        snakemake.input.status,
        snakemake.input.metrics,
        snakemake.input.view,
        snakemake.output.html,
        snakemake.output.csv,
        snakemake.params.rejected,
        snakemake.params.config,
        snakemake.params.source,
    )
