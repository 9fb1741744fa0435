#!/usr/bin/env bash
# The main job on the embedded default data: sample → convert → inspect → annotate → train → evaluate.
# Sets itself up on first use. Output goes to demo_out/ (or $1).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TORCH_HOME="${TORCH_HOME:-$PWD/.cache/torch}"
OUT="${1:-demo_out}"
M=".venv/bin/mcapprog"
rm -rf "$OUT"
# Training: `mcapprog train`'s own defaults (ImageNet MobileNetV2 frozen, features cached, the recipe
# of docs/model.md); DEMO_TRAIN_ARGS adds to them. Prediction runs on a held-out test episode.
set -x
$M sample --out "$OUT/raw/aloha_mobile_cabinet" --count 12 --task cabinet
$M convert "$OUT/raw/aloha_mobile_cabinet" --out "$OUT/mcap" --workers 2
$M inspect "$OUT/mcap/cabinet/episode_0.mcap"
$M annotate "$OUT/mcap/cabinet" --rules rules/cabinet.toml --report "$OUT/annotate.csv" --plot "$OUT/plots"
$M train --data "$OUT/mcap/cabinet" --run-dir "$OUT/runs/demo" ${DEMO_TRAIN_ARGS:-}
$M evaluate "$OUT/runs/demo"
TEST_EP=$(.venv/bin/python -c 'import json, sys; print(json.load(open(sys.argv[1]))["test"][0])' "$OUT/runs/demo/split.json")
$M predict "$OUT/runs/demo" "$TEST_EP"
$M inspect "$TEST_EP"
