"""Loader throughput: decoded + resized frames/s through FrameDataset/DataLoader vs a bare cv2 loop.

Floor, measured in the same run over the same JPEG bytes (already in memory):
    for b in jpegs: cv2.resize(cv2.imdecode(b, flag), (S, S), INTER_AREA)     cv2.setNumThreads(1)
Loader: FrameDataset (pread from the MCAP through EpisodeReader.jpeg, decode, resize, to tensor)
in a DataLoader with 1 and 2 workers (persistent, warmed up). Bars: 1 worker ≥ 0.8× the floor,
2 workers ≥ 1.6×. Medians of 5 interleaved rounds (--rounds; this VM's neighbours add ±10 % noise).

    .venv/bin/python bench/bench_loader.py [--size 224] [--frames 1200]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progress_model.dataset import FrameDataset, decode_flag, find_episodes, frame_loader  # noqa: E402
from progress_model.sample_data import annotated_sample  # noqa: E402

REAL_NOISE = 32.0  # camera noise giving JPEGs of real Mobile ALOHA size (~60 KB at q50)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds; medians are reported")
    ap.add_argument("--data", type=Path, default=None, help="annotated episodes (default: generate 3)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as tmp:
        paths = (
            [args.data]
            if args.data
            else [annotated_sample(Path(tmp) / "s", count=3, frames=500, sensor_noise=REAL_NOISE)[0].parent]
        )
        refs = find_episodes(paths, ["cam_high"])
        items = [(i, int(k)) for i, r in enumerate(refs) for k in range(r.frame_count)][: args.frames]
        ds = FrameDataset(refs, ["cam_high"], args.size, items)
        jpegs = [ds.readers.get(i).jpeg("cam_high", k) for i, k in items]
        flag = decode_flag(refs[0].image_size, args.size)
        print(
            f"{len(items)} frames, JPEG mean {np.mean([len(b) for b in jpegs]) / 1024:.1f} KiB, "
            f"{refs[0].image_size[1]}x{refs[0].image_size[0]} → {args.size}², decode flag {flag}"
        )

        def floor() -> float:
            t = time.perf_counter()
            for b in jpegs:
                img = cv2.imdecode(np.frombuffer(b, np.uint8), flag)
                cv2.resize(img, (args.size, args.size), interpolation=cv2.INTER_AREA)
            return len(jpegs) / (time.perf_counter() - t)

        loaders = {n: frame_loader(ds, args.batch_size, n, persistent_workers=True) for n in (1, 2)}

        def through(n: int) -> float:
            t = time.perf_counter()
            count = sum(x.shape[0] for x in loaders[n])
            return count / (time.perf_counter() - t)

        for n in loaders:  # warm up: fork, open files, build the message indexes
            through(n)
        samples: dict[str, list[float]] = {"floor": [], "1": [], "2": []}
        for _ in range(args.rounds):
            samples["floor"].append(floor())
            samples["1"].append(through(1))
            samples["2"].append(through(2))
        med = {k: statistics.median(v) for k, v in samples.items()}

    ok = True
    print(f"floor (bare cv2 decode+resize, 1 thread): {med['floor']:.0f} frames/s")
    for n, bar in (("1", 0.8), ("2", 1.6)):
        r = med[n] / med["floor"]
        passed = r >= bar
        ok &= passed
        print(
            f"loader {n} worker(s): {med[n]:.0f} frames/s → {r:.2f}× floor (bar ≥ {bar}) {'PASS' if passed else 'FAIL'}"
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
