#!/usr/bin/env bash
# Set up the project's .venv (Python 3.12) with the pinned dependency set. Idempotent and quick
# when nothing changed; reinstalls when requirements.lock or pyproject.toml change.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
    if [ -n "${PYTHON:-}" ]; then echo "$PYTHON"; return; fi
    local v
    v=$(cat .python-version 2>/dev/null || echo 3.12)
    if command -v pyenv >/dev/null 2>&1 && pyenv prefix "$v" >/dev/null 2>&1; then
        echo "$(pyenv prefix "$v")/bin/python"; return
    fi
    for c in "python$v" python3.12 python3.13 python3; do
        if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info < (3, 12))'; then
            command -v "$c"; return
        fi
    done
    echo "error: Python >= 3.12 not found (lerobot 0.6 needs it); set PYTHON=/path/to/python3.12" >&2
    exit 1
}

stamp=.venv/.mcapprog-installed
want=$(cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    if [ ! -x .venv/bin/python ]; then
        py=$(find_python)
        echo "setup: creating .venv with $("$py" --version)" >&2
        "$py" -m venv .venv
    fi
    echo "setup: installing the pinned dependencies (first time: a few minutes, torch is large)" >&2
    .venv/bin/python -m pip install -q --upgrade pip
    # --no-compile: pip byte-compiles one file at a time (torch's thousands: 35 s of an 86 s install
    # on a fresh venv, 2-core VM, pip cache warm); compileall on every core does it below
    .venv/bin/python -m pip install -q --no-compile -r requirements.lock
    # torchcodec left the pinned set (pyproject.toml says why); a .venv from before drops it
    if .venv/bin/python -m pip show -q torchcodec >/dev/null 2>&1; then
        .venv/bin/python -m pip uninstall -q -y torchcodec
    fi
    # compat: a plain .pth path entry; the default import hook costs ~15 ms per start-up
    .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e . --config-settings editable_mode=compat
    echo "$want" > "$stamp"
fi
# Bytecode for site-packages, once per install. These machines set PYTHONDONTWRITEBYTECODE, so
# Python never writes what it compiles: without this every process recompiles what it imports.
# Measured (2-core VM, 2026-12-24): `import torch, torchvision` 4.9-5.5 s → 2.0 s, lerobot's
# dataset module 9.3 → 3.1 s, in each test worker and launched CLI; compiling takes ~11 s.
bytecode=.venv/.mcapprog-bytecode
if [ "$(cat "$bytecode" 2>/dev/null)" != "$want" ]; then
    site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    .venv/bin/python -m compileall -q -j 0 "$site" >/dev/null 2>&1 || true  # a few vendored py2/template files do not compile
    echo "$want" > "$bytecode"
fi
# Bytecode for the project's own modules (site-packages got theirs above). Python writes it
# on first import unless PYTHONDONTWRITEBYTECODE is set, as on these machines; without it every
# `mcapprog` start-up compiles ~50 ms of source. Quick: only changed files are compiled.
.venv/bin/python -m compileall -q mcaptools progress_model >/dev/null
# Offline ImageNet weights for MobileNetV2 (the default backbone, --recipe paper, the learns test)
# and EfficientNet-Lite2 (--backbone efficientnet_lite2), checked by sha256.
if [ -f scripts/fetch_weights.sh ]; then
    bash scripts/fetch_weights.sh
fi
