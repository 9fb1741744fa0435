"""Head training from the feature cache vs recomputing frozen ResNet18 features at 224×224, per epoch.

Both sides train the same head on the same sampled sequences (segments + variable frame rate,
seeded) with Adam. "Recompute" is what `--no-cache` training does every epoch: read and
decode the JPEGs (DataLoader, 2 workers), run the frozen backbone (bf16 autocast +
channels_last where the CPU has bf16, as the cache does), then the head step. "Cached" gathers
the fp16 SPP rows from the memory-mapped cache, then the same head step. Bar: cached ≥ 50×
faster per epoch. Medians of 3, interleaved; the one-off extraction time is printed too.

    .venv/bin/python bench/bench_cache.py [--episodes 4] [--backbone resnet18]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progress_model.cache import resolve_precision  # noqa: E402
from progress_model.dataset import Sampling, SequenceDataset, find_episodes, frame_loader, sample_indices  # noqa: E402
from progress_model.features import filled_cache_source  # noqa: E402
from progress_model.model import ModelConfig, build_model  # noqa: E402
from progress_model.sample_data import annotated_sample  # noqa: E402
from progress_model.train import TrainConfig, cached_batch, frames_batch_features, make_optimizer, train_step  # noqa: E402

REAL_NOISE = 32.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--samples", type=int, default=4, help="sequences per episode per epoch")
    ap.add_argument("--batch-size", type=int, default=8)  # TrainConfig default
    args = ap.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        paths = annotated_sample(Path(tmp) / "s", count=args.episodes, frames=400, sensor_noise=REAL_NOISE)
        cams = ["cam_high", "cam_left_wrist", "cam_right_wrist"]
        refs = find_episodes(paths, cams)
        model = build_model(ModelConfig(backbone=args.backbone, weights="none"))
        model.train()
        device = torch.device("cpu")
        precision = resolve_precision("auto", device)
        rng = np.random.default_rng(0)
        seqs = [(i, sample_indices(rng, r, Sampling())) for i, r in enumerate(refs) for _ in range(args.samples)]
        n_images = sum(len(s) for _, s in seqs) * len(cams)
        print(
            f"{args.backbone} frozen, 224², {precision}; one epoch = {len(seqs)} sequences, {n_images} images "
            f"({args.episodes} episodes, 3 views)"
        )

        t = time.perf_counter()
        source = filled_cache_source(
            model, refs, cams, Path(tmp) / "cache", precision, [s for _, s in seqs], num_workers=2
        )
        print(f"one-off cache extraction of those frames: {time.perf_counter() - t:.1f} s")
        opt = make_optimizer(model, TrainConfig())
        batches = [seqs[i : i + args.batch_size] for i in range(0, len(seqs), args.batch_size)]

        def cached_epoch() -> float:
            t0 = time.perf_counter()
            for batch in batches:
                b = cached_batch(source, refs, batch)
                train_step(model, opt, b["feats"], b["lengths"], b["progress"], b["mask"], device)
            return time.perf_counter() - t0

        loader = frame_loader(SequenceDataset(refs, cams, 224, seqs), args.batch_size, 2, persistent_workers=True)

        def recompute_epoch() -> float:
            t0 = time.perf_counter()
            for b in loader:
                feats = frames_batch_features(model, b["frames"], precision, device)
                train_step(model, opt, feats, b["lengths"].tolist(), b["progress"], b["mask"], device)
            return time.perf_counter() - t0

        cached_epoch()  # warm-up
        samples: dict[str, list[float]] = {"cached": [], "recompute": []}
        for _ in range(3):
            samples["cached"].append(cached_epoch())
            samples["recompute"].append(recompute_epoch())
        med = {k: statistics.median(v) for k, v in samples.items()}

    ratio = med["recompute"] / med["cached"]
    ok = ratio >= 50
    print(
        f"epoch from cache: {med['cached']:.3f} s; recomputing features: {med['recompute']:.2f} s "
        f"→ cache {ratio:.0f}× faster (bar ≥ 50) {'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
