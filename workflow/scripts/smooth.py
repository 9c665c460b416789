from spineflow.pipeline import smooth_subject
from spineflow.workflow_support import logged

with logged(snakemake.log[0]):
    smooth_subject(snakemake.wildcards.subject, snakemake.input.raw, snakemake.output.smoothed,
                   snakemake.output.conventional, snakemake.output.interfaces,
                   snakemake.params.config)
