from spineflow.pipeline import qc_subject
from spineflow.stage import run_isolated
from spineflow.workflow_support import failing_job, logged

subject = snakemake.wildcards.subject
with logged(snakemake.log[0]), failing_job("qc", subject):
    run_isolated(qc_subject, subject, snakemake.params.subject_folder, snakemake.output.qc,
                 snakemake.output.status, snakemake.params.config, subject=subject, stage="qc",
                 folders=[snakemake.output.qc], status_files=[snakemake.output.status])
