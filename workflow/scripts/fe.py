from spineflow.fe.stage import fe_subject
from spineflow.stage import run_isolated
from spineflow.workflow_support import failing_job, logged

subject = snakemake.wildcards.subject
with logged(snakemake.log[0]), failing_job("fe", subject):
    run_isolated(
        fe_subject,
        subject,
        snakemake.input.smoothed,
        snakemake.output.fe,
        snakemake.params.config,
        subject=subject,
        stage="fe",
        folders=[snakemake.output.fe],
    )
