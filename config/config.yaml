# spineflow defaults. A user's config needs only `samples:`; every other key defaults
# from this file and is validated by workflow/schemas/config.schema.yaml.

# Sample sheet (TSV): columns subject, segmentation, optional scheme, optional discs.
# Relative paths inside the sheet resolve against the sheet's folder; the sheet path
# itself resolves against the working directory (--directory).
samples: config/samples.tsv

# Where per-subject outputs go (relative to the working directory).
results: results

# Cohort report outputs.
report:
  html: reports/cohort_qc.html
  csv: reports/cohort_metrics.csv

# SPINEPS endplate voxels (200 + X): join their disc 100 + X ("disc", as the paper),
# the nearest vertebra ("vertebra"), or are dropped ("ignore"). Endplates whose disc is
# not in the image join the nearest vertebra under "disc".
endplates: disc

meshing:
  # 26-connected fragments smaller than this fraction of a structure's largest
  # component are noise and dropped (recorded); larger components are kept as shells.
  min_fragment_fraction: 0.05
  # Structures with fewer voxels than this are not meshed (recorded in the manifest).
  min_structure_voxels: 100
  # Fill cavities enclosed inside a structure before meshing.
  fill_cavities: true
