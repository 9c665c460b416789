#!/usr/bin/env bash
# Set up spineflow on a fresh Debian machine: system libraries (apt), a virtual
# environment at .venv in the repository root, the package with its pinned
# dependencies, Snakemake and the SLURM executor plugin. Safe to run again.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

# open3d needs libusb-1.0-0, pymeshlab libgl1 (and OpenMP); chromium runs the report test;
# calculix-ccx (CalculiX 2.20) solves the FE models in the tests.
apt_packages=(libusb-1.0-0 libgl1 libgomp1 libegl1 chromium fonts-dejavu-core calculix-ccx)
missing=()
for package in "${apt_packages[@]}"; do
  dpkg -s "$package" >/dev/null 2>&1 || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo_cmd=""
  [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $sudo_cmd apt-get update -qq
  $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test,bench,cluster]"
# compile (and cache) the numba kernels (QC, fairing, relaxation) once here, not in a
# cohort's first jobs
.venv/bin/python -m spineflow.warm_up
.venv/bin/python -c "import open3d, pymeshlab, nibabel, skimage, snakemake, tetgen, meshio, spineflow" \
  && echo "spineflow is set up in $repo/.venv"
