from spineflow.pipeline import mesh_subject
from spineflow.stage import run_isolated
from spineflow.workflow_support import failing_job, logged

subject = snakemake.wildcards.subject
with logged(snakemake.log[0]), failing_job("mesh", subject):
    run_isolated(
        mesh_subject,
        subject,
        snakemake.params.segmentation,
        snakemake.output[0],
        snakemake.params.scheme,
        snakemake.params.discs,
        snakemake.params.config,
        snakemake.params.first_level,
        snakemake.params.label,
        subject=subject,
        stage="mesh",
        folders=[snakemake.output[0]],
    )
