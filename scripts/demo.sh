#!/usr/bin/env bash
# The main job on the embedded default data: sample (hard profile) → convert → inspect → annotate → train →
# evaluate → predict.
# Sets itself up on first use. Output goes to demo_out/ (or $1).
set -euo pipefail
OUT="${1:+$(realpath -m -- "$1")}"  # before the cd below: a relative folder is the caller's
cd "$(dirname "$0")/.."
OUT="${OUT:-$PWD/demo_out}"
# Rerunning replaces an earlier demo's folder (marked); any other existing path is left alone.
if [ -e "$OUT" ] && [ ! -f "$OUT/.mcapprog-demo" ]; then
  echo "demo: $OUT exists and is not an earlier demo's output; name a new folder" >&2
  exit 1
fi
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TORCH_HOME="${TORCH_HOME:-$PWD/.cache/torch}"
M=".venv/bin/mcapprog"
rm -rf "$OUT"
mkdir -p "$OUT" && touch "$OUT/.mcapprog-demo"
# Training: `mcapprog train`'s own defaults (ImageNet MobileNetV2 frozen, features cached, the recipe
# of docs/model.md); DEMO_TRAIN_ARGS adds to them. Prediction runs on a held-out test episode.
set -x
$M sample --out "$OUT/raw/aloha_mobile_cabinet" --count 12 --task cabinet --hard
$M convert "$OUT/raw/aloha_mobile_cabinet" --out "$OUT/mcap" --workers 2
$M inspect "$OUT/mcap/cabinet/episode_0.mcap"
$M annotate "$OUT/mcap/cabinet" --rules rules/cabinet.toml --report "$OUT/annotate.csv" --plot "$OUT/plots"
$M train --data "$OUT/mcap/cabinet" --run-dir "$OUT/runs/demo" ${DEMO_TRAIN_ARGS:-}
$M evaluate "$OUT/runs/demo"
TEST_EP=$(.venv/bin/python -c 'import json, sys; print(json.load(open(sys.argv[1]))["test"][0])' "$OUT/runs/demo/split.json")
$M predict "$OUT/runs/demo" "$TEST_EP"
$M inspect "$TEST_EP"
