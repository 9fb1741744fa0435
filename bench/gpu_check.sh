#!/usr/bin/env bash
# The GPU path in one run (bench/gpu_check.py): ≤ 8 minutes on one GPU; `--tiny` runs it on a CPU in seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || bash scripts/setup.sh
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TORCH_HOME="${TORCH_HOME:-$PWD/.cache/torch}"
exec .venv/bin/python bench/gpu_check.py "$@"
