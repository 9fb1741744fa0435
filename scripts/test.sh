#!/usr/bin/env bash
# Set up (if needed) and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TORCH_HOME="${TORCH_HOME:-$PWD/.cache/torch}"
# One pytest-xdist worker per core, each test file on one worker (its module fixtures built once;
# the session's shared data is built once for all workers, tests/conftest.py `shared`). Measured
# on the 2-core VM (issue 22's note): MCAPPROG_TEST_WORKERS=0 runs the suite in this process alone.
workers="${MCAPPROG_TEST_WORKERS:-auto}"
if [[ "$workers" == 0 || " $* " == *" -n "* || " $* " == *" -p no:xdist "* ]]; then
    exec .venv/bin/python -m pytest "$@"
fi
exec .venv/bin/python -m pytest -n "$workers" --dist loadfile "$@"
