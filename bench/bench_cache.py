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
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progress_model.cache import extract, prepare_for_extraction, resolve_precision  # noqa: E402
from progress_model.dataset import Sampling, SequenceDataset, find_episodes, pad_collate, sample_indices, worker_init  # noqa: E402
from progress_model.features import filled_cache_source  # noqa: E402
from progress_model.model import ModelConfig, build_model  # noqa: E402
from progress_model.sample_data import annotated_sample  # noqa: E402
from progress_model.train import _pad_features, masked_l1  # noqa: E402

REAL_NOISE = 32.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--batch-size", type=int, default=4)
    args = ap.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        paths = annotated_sample(Path(tmp) / "s", count=args.episodes, frames=400, sensor_noise=REAL_NOISE)
        cams = ["cam_high", "cam_left_wrist", "cam_right_wrist"]
        refs = find_episodes(paths, cams)
        model = build_model(ModelConfig(backbone=args.backbone, weights="none"))
        device = torch.device("cpu")
        precision = resolve_precision("auto", device)
        rng = np.random.default_rng(0)
        seqs = [(i, sample_indices(rng, r, Sampling())) for i, r in enumerate(refs) for _ in range(2)]
        n_images = sum(len(s) for _, s in seqs) * len(cams)
        print(f"{args.backbone} frozen, 224², {precision}; one epoch = {len(seqs)} sequences, {n_images} images "
              f"({args.episodes} episodes, 3 views)")

        t = time.perf_counter()
        source = filled_cache_source(model, refs, cams, Path(tmp) / "cache", precision, [s for _, s in seqs], num_workers=2)
        print(f"one-off cache extraction of those frames: {time.perf_counter() - t:.1f} s")
        opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        batches = [seqs[i : i + args.batch_size] for i in range(0, len(seqs), args.batch_size)]

        def head_step(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> None:
            model.train()
            pred, _ = model(x)
            loss = masked_l1(pred, y, mask)
            opt.zero_grad()
            loss.backward()
            opt.step()

        def cached_epoch() -> float:
            t0 = time.perf_counter()
            for batch in batches:
                head_step(*_pad_features([source.get(e, s) for e, s in batch], [refs[e].labels(s) for e, s in batch]))
            return time.perf_counter() - t0

        loader = DataLoader(
            SequenceDataset(refs, cams, 224, seqs), batch_size=args.batch_size, num_workers=2,
            collate_fn=pad_collate, worker_init_fn=worker_init, persistent_workers=True,
        )

        def recompute_epoch() -> float:
            t0 = time.perf_counter()
            for b in loader:
                x = b["frames"]
                prepare_for_extraction(model, precision)
                feats = extract(model, x.flatten(0, 2), precision).view(*x.shape[:3], -1)
                model.backbone.to(memory_format=torch.contiguous_format)
                head_step(feats, b["progress"], b["mask"])
            return time.perf_counter() - t0

        cached_epoch()  # warm-up
        samples: dict[str, list[float]] = {"cached": [], "recompute": []}
        for _ in range(3):
            samples["cached"].append(cached_epoch())
            samples["recompute"].append(recompute_epoch())
        med = {k: statistics.median(v) for k, v in samples.items()}

    ratio = med["recompute"] / med["cached"]
    ok = ratio >= 50
    print(f"epoch from cache: {med['cached']:.3f} s; recomputing features: {med['recompute']:.2f} s "
          f"→ cache {ratio:.0f}× faster (bar ≥ 50) {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
