#!/usr/bin/env bash
# Set up (if needed), lint (ruff) and run the default test suite. Extra arguments go to pytest.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup.sh"
cd "$repo"
# lint first (configuration in pyproject.toml), then the tests
.venv/bin/ruff check src tests benchmarks workflow/scripts
exec .venv/bin/python -m pytest "$@"
