#!/usr/bin/env bash
# Set up (if needed) and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TORCH_HOME="${TORCH_HOME:-$PWD/.cache/torch}"
exec .venv/bin/python -m pytest "$@"
