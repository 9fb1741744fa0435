#!/usr/bin/env bash
# Set up (if needed) and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TORCH_HOME="${TORCH_HOME:-$PWD/.cache/torch}"
# One pytest-xdist worker per core, each test file on one worker (its module fixtures built once;
# the session's shared data is built once for all workers, tests/conftest.py `shared`), each worker
# and what it launches on one intra-op thread: two workers of torch's default two threads each
# oversubscribe the cores (torch's OpenMP threads wait for each other). Clean clone, 2-core VM,
# 2026-12-24: the suite alone took 435-450 s in one process, 538 s on 2 workers × 2 threads,
# 330 s on 2 workers × 1 thread. MCAPPROG_TEST_WORKERS=0 runs it in this process alone.
workers="${MCAPPROG_TEST_WORKERS:-auto}"
if [[ "$workers" == 0 || " $* " == *" -n "* || " $* " == *" -p no:xdist "* ]]; then
    exec .venv/bin/python -m pytest "$@"
fi
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest -n "$workers" --dist loadfile "$@"
