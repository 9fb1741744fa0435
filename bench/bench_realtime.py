"""Online prediction in real time: an episode replayed at 50 Hz through the `Predictor`.

Frame k becomes available at t0 + k × 20 ms (decoded to the model's input size beforehand, as a
camera driver plus resize would hand it over); the signals arrive with every frame. Whenever the
Predictor is free it takes the newest frame, skipping the ones it had no time for (the model is
trained at variable frame rates), with the task's start rule run on every signal row.

Reported: frames processed, lag (time from a frame's arrival to its progress), and MAE inside the
action of (a) what was on display at each frame's time (the last value emitted by then: the
figure that matters online), (b) each emitted value against its own frame, (c) offline
`predict_episodes` (every frame). Bars: (a) within 3 points of (c); median lag < 100 ms.

    .venv/bin/python bench/bench_realtime.py [--run .cache/bench-learning/run] [--episode FILE]

Default run: the learning benchmark's (run bench/bench_learning.py first); default episode: the
first of its test split (a copy is predicted offline, the original is not touched).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcaptools import contract  # noqa: E402
from mcaptools.episode.reader import EpisodeReader  # noqa: E402
from progress_model.dataset import decode_flag, decode_frame  # noqa: E402
from progress_model.predict import Predictor, default_rules, predict_episodes, signals_prefix  # noqa: E402

FPS = contract.FPS


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--run", type=Path, default=Path(__file__).resolve().parents[1] / ".cache" / "bench-learning" / "run"
    )
    ap.add_argument("--episode", type=Path, default=None)
    args = ap.parse_args()
    episode = args.episode or Path(json.loads((args.run / "split.json").read_text())["test"][0])

    with EpisodeReader(episode) as r:
        info, seg, signals = r.info, r.segment, r.signals()
        p = Predictor.load(args.run, rules=default_rules(info.task))
        flag = decode_flag(tuple(info.image_size), p.size)  # type: ignore[arg-type]
        frames = [
            {c: decode_frame(r.jpeg(c, k), p.size, flag, info.color_order) for c in p.cameras}
            for k in range(info.frame_count)
        ]
    if seg is None:
        raise SystemExit(f"{episode}: not annotated")
    labels = np.asarray(contract.progress_labels(info.frame_count, seg)[0])
    torch.set_num_threads(torch.get_num_threads())

    p.reset()
    emitted: list[tuple[int, float, float]] = []  # (frame, progress, seconds after t0)
    t0 = time.perf_counter()
    last = -1
    while True:
        now = time.perf_counter() - t0
        newest = min(int(now * FPS), info.frame_count - 1)
        if newest == last:
            if newest == info.frame_count - 1:
                break
            time.sleep(max(0.0, (newest + 1) / FPS - now))
            continue
        value = p.step(frames[newest], signals_prefix(signals, newest + 1), frame=newest)
        emitted.append((newest, value, time.perf_counter() - t0))
        last = newest

    done = np.array([e[2] for e in emitted])
    idx = np.array([e[0] for e in emitted])
    vals = np.array([e[1] for e in emitted])
    lag = done - idx / FPS
    inside = np.arange(seg.start_frame, seg.end_frame + 1)
    # on display at the end of frame k's slot: the last value emitted by then (0 before any)
    shown = np.zeros(info.frame_count)
    pos = np.searchsorted(done, (np.arange(info.frame_count) + 1) / FPS, side="right") - 1
    shown[pos >= 0] = vals[pos[pos >= 0]]
    mae_shown = 100 * np.abs(shown[inside] - labels[inside]).mean()
    in_action = (idx >= seg.start_frame) & (idx <= seg.end_frame)
    mae_emitted = 100 * np.abs(vals[in_action] - labels[idx[in_action]]).mean()

    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / episode.name
        shutil.copy(episode, copy)
        (offline,) = predict_episodes(args.run, [copy], rules=default_rules(info.task))

    print(
        f"== real-time replay at {FPS} Hz: {episode.name} ({info.task}, {info.frame_count} frames, action {seg.start_frame}–{seg.end_frame})"
    )
    print(
        f"processed {len(emitted)} of {info.frame_count} frames ({100 * len(emitted) / info.frame_count:.0f} %), "
        f"{1000 * np.median(np.diff(done)):.1f} ms per step (median)"
    )
    print(
        f"lag: median {1000 * np.median(lag):.1f} ms, p95 {1000 * np.percentile(lag, 95):.1f} ms, max {1000 * lag.max():.1f} ms"
    )
    print(f"start found at {p.started_at}, known at frame {p.detected_at} (annotated {seg.start_frame})")
    print(
        f"MAE in action: on display {mae_shown:.2f}, emitted {mae_emitted:.2f}, offline every frame {offline['mae_action']:.2f}"
    )
    ok_mae = mae_shown <= offline["mae_action"] + 3.0
    ok_lag = float(np.median(lag)) < 0.1
    print(
        f"on display within 3 points of offline: {'PASS' if ok_mae else 'FAIL'}; median lag < 100 ms: {'PASS' if ok_lag else 'FAIL'}"
    )
    return 0 if ok_mae and ok_lag else 1


if __name__ == "__main__":
    sys.exit(main())
