#!/usr/bin/env bash
# Set up (if needed), lint and format-check (ruff) and run the default test suite. Extra arguments go to pytest.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup.sh"
cd "$repo"
# lint and format check first (configuration in pyproject.toml), then the tests
.venv/bin/ruff check src tests benchmarks workflow/scripts
.venv/bin/ruff format --check src tests benchmarks workflow/scripts
# test files spread over up to 4 cores (pytest-xdist), each file on one worker
exec .venv/bin/python -m pytest -n auto --maxprocesses 4 --dist loadfile "$@"
