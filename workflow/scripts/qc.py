from spineflow.pipeline import qc_subject
from spineflow.workflow_support import logged

with logged(snakemake.log[0]):
    qc_subject(snakemake.wildcards.subject, snakemake.params.subject_folder, snakemake.output.qc,
               snakemake.output.status, snakemake.params.config)
