from spineflow.workflow_support import logged
from spineflow.pipeline import mesh_subject

with logged(snakemake.log[0]):
    mesh_subject(snakemake.wildcards.subject, snakemake.params.segmentation, snakemake.output[0],
                 snakemake.params.scheme, snakemake.params.discs, snakemake.params.config)
