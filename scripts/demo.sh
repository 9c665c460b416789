#!/usr/bin/env bash
# Set up (if needed) and run the whole pipeline on the bundled demo cohort.
# Outputs: demo-run/results/<subject>/..., demo-run/reports/cohort_qc.html
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup.sh"
cd "$repo"
.venv/bin/spineflow demo-cohort demo-run
exec .venv/bin/snakemake -s "$repo/Snakefile" --directory demo-run \
  --configfile demo-run/config.yaml --cores "${CORES:-2}" --keep-going "$@"
