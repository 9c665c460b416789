# spineflow on one machine (Snakemake 9 profile; docs/cluster.md):
#   snakemake -s <repo>/Snakefile --directory <dir> --configfile <dir>/config.yaml \
#       --profile <repo>/workflow/profiles/workstation
# Command-line options override these (e.g. --cores 8, --resources mem_mb=32000).
cores: all
# One bad subject never stops the cohort: the stages record input errors as failed and
# keep-going also lets independent subjects finish if a job crashes outright.
keep-going: true
# After an interruption (kill, power loss) jobs whose outputs Snakemake had not finished
# are re-run instead of stopping with "incomplete files".
rerun-incomplete: true
# A job that failed for an environmental reason (disk full, I/O error, out of memory,
# killed) exits non-zero with nothing recorded; it is tried once more, and a later plain
# rerun redoes it too. Input problems are recorded instead (the job succeeds): no retry.
retries: 1
printshellcmds: true
latency-wait: 5
# The rules size mem_mb/runtime from the input (spineflow.resources); give Snakemake the
# machine's memory so parallel jobs never oversubscribe it, e.g. --resources mem_mb=20000.
default-resources:
  mem_mb: 1000
  runtime: 30
