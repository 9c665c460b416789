from spineflow.pipeline import cohort_report
from spineflow.workflow_support import failing_job, logged

with logged(snakemake.log[0]), failing_job("report"):
    cohort_report(snakemake.params.results, snakemake.output.html, snakemake.output.csv,
                  snakemake.params.subjects, snakemake.params.rejected, snakemake.params.config)
