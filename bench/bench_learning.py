"""Learning benchmark: does `mcapprog train`'s default recipe read the scene, or count frames?

Data: the sample generator's hard profile (`generate(hard=True)`), all six tasks, 12 episodes each
by default (0.6 of the default length each, 120–300 frames, so extraction stays ~30k images), converted and annotated by the project's own pipeline with rules/<task>.toml:
action lengths spread 3.4× (so counting frames is a poor guess: Average-Index whole MAE ≥ 10,
as in the paper's Table 2), one place per task as in real recordings (per episode: lighting,
object placement, stopping distance), object cues that move on a per-episode random pace and only
in some phases of each task, per-camera auto-exposure changes and sensor noise.

Run: the default TrainConfig (only data, run dir and cache dir are set), trained from scratch on
the seeded split (per task: 8 train, 2 validation, 2 test), evaluated on the test split with the
shortcut audit. A ridge regression on the same cached features (per frame, no time at all) is
printed as a reference for what the images carry.

Bars (`LearningBars()` defaults): whole ≤ 0.5 × Average-Index; every quartile ≤ 12; noise and
frozen-first-frame whole ≥ 2× plain; half and double frame rate within 2 points of plain.

    .venv/bin/python bench/bench_learning.py [--episodes 8] [--root .cache/bench-learning] [--set lr=1e-4 ...]

The data and the feature cache are kept under --root, so reruns (e.g. ablations with --set) train
the head only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcaptools.contract import TASKS  # noqa: E402
from progress_model.config import TrainConfig  # noqa: E402
from progress_model.evaluate import LearningBars, run_failures  # noqa: E402
from progress_model.sample_data import annotated_tasks  # noqa: E402

SENSOR_NOISE = 8.0


def parse_set(items: list[str]) -> dict[str, object]:
    """key=value overrides of TrainConfig fields, typed like the field's default."""
    types = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
    out: dict[str, object] = {}
    for item in items:
        key, _, raw = item.partition("=")
        key = key.replace("-", "_")
        if key not in types:
            raise SystemExit(f"--set {item}: no TrainConfig field {key!r}")
        t = str(types[key])
        out[key] = (
            raw.lower() in ("1", "true", "yes")
            if t == "bool"
            else int(raw)
            if t == "int"
            else float(raw)
            if t == "float"
            else raw
        )
    return out


def ridge_reference(run_dir: Path, cache_dir: Path) -> dict[str, float]:
    """Per-frame ridge regression (standardised SPP vectors, all views) on the run's split: MAE %."""
    from progress_model.dataset import find_episodes, select
    from progress_model.evaluate import evaluate, summarize
    from progress_model.features import filled_cache_source
    from progress_model.runs import open_run_for_eval

    run = open_run_for_eval(run_dir)
    cams = run.model.cfg.cameras
    refs = find_episodes(run.config.data, cams)
    parts = {k: select(refs, run.split[k]) for k in ("train", "test")}
    src = {k: filled_cache_source(run.model, v, cams, cache_dir, run.precision()) for k, v in parts.items()}
    xs = [
        src["train"].get(i, r.frames).numpy().reshape(r.length, -1).astype(np.float32)
        for i, r in enumerate(parts["train"])
    ]
    x = np.concatenate(xs)
    y = np.concatenate([r.labels(r.frames) for r in parts["train"]])
    mu, sd = x.mean(0), x.std(0) + 1e-2
    xs_ = (x - mu) / sd
    a = np.linalg.solve(xs_ @ xs_.T + len(x) * np.eye(len(x)), y - y.mean())  # dual form: n ≪ dims
    w = xs_.T @ a

    def predict(ep: int, frames: np.ndarray) -> np.ndarray:
        f = src["test"].get(ep, frames).numpy().reshape(len(frames), -1)
        return np.clip(((f - mu) / sd) @ w + y.mean(), 0, 1)

    return summarize(evaluate(predict, parts["test"]))["frame_weighted"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=12, help="episodes per task (≥ 8)")
    ap.add_argument("--frame-scale", type=float, default=0.6, help="episode length relative to the sample default")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1] / ".cache" / "bench-learning")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a TrainConfig default")
    ap.add_argument("--no-ridge", action="store_true", help="skip the ridge reference")
    args = ap.parse_args()

    t0 = time.perf_counter()
    data = args.root / f"data-{args.episodes}-{args.frame_scale:g}"
    episodes = annotated_tasks(
        data, TASKS, args.episodes, frame_scale=args.frame_scale, hard=True, sensor_noise=SENSOR_NOISE
    )
    t_data = time.perf_counter() - t0
    print(f"data: {len(episodes)} annotated episodes ({len(TASKS)} tasks × {args.episodes}) in {data} ({t_data:.0f} s)")

    from progress_model.train import train

    overrides = parse_set(args.set)
    fields = {
        "data": [str(data)],
        "run_dir": str(args.root / "run"),
        "cache_dir": str(args.root / "features"),
        **overrides,
    }
    cfg = TrainConfig(**fields)  # type: ignore[arg-type]
    print("recipe:", "defaults" if not overrides else f"defaults with {overrides}")
    t1 = time.perf_counter()
    run = train(cfg, overwrite=True)
    t_train = time.perf_counter() - t1
    res = json.loads((run / "eval" / "results.json").read_text())
    print((run / "eval" / "report.md").read_text())
    if not args.no_ridge:
        r = ridge_reference(run, Path(cfg.cache_dir or args.root / "features"))
        print("ridge reference (per frame, no time): " + ", ".join(f"{k} {v:.2f}" for k, v in r.items()))
    metrics = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    best = [m for m in metrics if m["best"]][-1]
    print(
        f"epochs run {len(metrics)}, best epoch {best['epoch']} (step {best['step']}), "
        f"data {t_data:.0f} s, train + evaluate {t_train:.0f} s"
    )
    s = res["summaries"]
    ai, model = s["Average-Index"]["frame_weighted"]["whole"], s[run.name]["frame_weighted"]["whole"]
    print(
        f"whole MAE: model {model:.2f} vs Average-Index {ai:.2f} (ratio {model / ai:.2f}), Static {s['Static 0.5']['frame_weighted']['whole']:.2f}"
    )
    if ai < 10:
        print(f"FAIL: the data is too easy to count (Average-Index whole {ai:.2f} < 10)")
        return 1
    failures = run_failures(res, run.name, LearningBars())
    for f in failures:
        print("FAIL:", f)
    print("PASS" if not failures else f"{len(failures)} bar(s) missed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
