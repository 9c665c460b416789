from spineflow.pipeline import cohort_report
from spineflow.workflow_support import logged

with logged(snakemake.log[0]):
    cohort_report(snakemake.params.results, snakemake.output.html, snakemake.output.csv,
                  snakemake.params.subjects, snakemake.params.rejected, snakemake.params.config)
