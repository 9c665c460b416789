# spineflow on a SLURM cluster (Snakemake 9 + snakemake-executor-plugin-slurm 2.8,
# installed by scripts/setup.sh; docs/cluster.md). Run it from a login node, inside
# tmux/screen, on a shared file system:
#   snakemake -s <repo>/Snakefile --directory <dir> --configfile <dir>/config.yaml \
#       --profile <repo>/workflow/profiles/slurm
# Command-line options override these (e.g. --jobs 500, --slurm-status-command squeue).
executor: slurm
# Jobs submitted/running at once (each is one subject's stage: small, 1 core).
jobs: 200
keep-going: true
rerun-incomplete: true
printshellcmds: true
# Shared file systems (NFS, Lustre) can show a job's output late on the login node.
latency-wait: 60
# A job that failed for an environmental reason (node failure, preemption, out of memory,
# disk full, I/O error) is tried once more; input problems are recorded, never retried.
retries: 1
max-jobs-per-second: 10
max-status-checks-per-second: 1
# The plugin waits this long after submitting before the first status query
# (plugin default 40 s; later checks back off up to 180 s).
slurm-init-seconds-before-status-checks: 20
# Keep sbatch logs of failed jobs only (.snakemake/slurm_logs/), delete them after 10 days.
slurm-delete-logfiles-older-than: 10
# Per-rule mem_mb/runtime come from spineflow.resources (sized from the input file);
# these are the fallbacks for rules without their own. Add your site's account and
# partition here (or with --default-resources) if the cluster needs them:
#   slurm_account: mylab
#   slurm_partition: short
default-resources:
  mem_mb: 1000
  runtime: 30
