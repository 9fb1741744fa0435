"""Throughput of `train` under torchrun per rank count: sharded feature extraction and head training.

For each rank count N (default 1 and 2) it launches `torchrun --nproc-per-node N` on this script's
worker, which (1) fills a fresh frozen-backbone cache for the sample episodes, every rank its
share of the (episode, camera) entries (images/s from the first to the last rank's barrier), and
(2) trains the head from that cache with the real `train` (epoch time and frames/s as
metrics.jsonl records them, medians over the epochs after the first). The CPU threads are split
between the ranks (OMP_NUM_THREADS = cores / N). A bare backbone forward at the same batch on one
process is printed as the reference for extraction (the GPU goal is extraction ≥ 70 % of it).

    .venv/bin/python bench/bench_scale.py [--ranks 1,2] [--episodes 4] [--backbone mobilenet_v2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]
CAMS = ["cam_high", "cam_left_wrist", "cam_right_wrist"]


def worker(args: argparse.Namespace) -> None:
    """One rank: extraction into a fresh cache, then `train` from it."""
    import torch

    from progress_model.cache import resolve_precision
    from progress_model.dataset import find_training_episodes
    from progress_model.distributed import start
    from progress_model.features import fill_cache
    from progress_model.model import ModelConfig, build_model
    from progress_model.train import TrainConfig, resolve_device, train

    ddp = start()
    device = ddp.device(resolve_device(args.device))
    refs = find_training_episodes([args.data], CAMS)
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone=args.backbone, weights="none")).to(device)
    precision = resolve_precision("auto", device)
    ddp.barrier()
    t0 = time.perf_counter()
    fill_cache(
        model, refs, CAMS, args.cache, precision, batch_size=args.extract_batch, num_workers=args.num_workers, ddp=ddp
    )
    extract_s = time.perf_counter() - t0
    images = sum(len(r.frames) for r in refs) * len(CAMS)
    run = Path(args.cache).parent / "run"
    cfg = TrainConfig.from_flat(
        data=[args.data],
        run_dir=str(run),
        backbone=args.backbone,
        weights="none",
        cache_dir=args.cache,
        epochs=args.epochs,
        samples_per_episode=args.samples,
        batch_size=args.batch_size,
        num_workers=0,
        eval_at_end=False,
        val_fraction=0.0,
        test_fraction=0.0,
        device=args.device,
        patience=0,
    )
    train(cfg, overwrite=True)
    if ddp.main:
        m = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()][1:]
        Path(args.out).write_text(
            json.dumps(
                {
                    "ranks": ddp.world,
                    "device": str(device),
                    "precision": precision,
                    "images": images,
                    "extract_s": extract_s,
                    "extract_images_per_s": images / extract_s,
                    "epoch_s": statistics.median(x["seconds"] for x in m),
                    "train_frames_per_s": statistics.median(x["frames_per_s"] for x in m),
                }
            )
        )


def bare_forward(backbone: str, batch: int, device: str) -> float:
    """Images/s of the frozen backbone alone on random frames (bf16 + channels_last where supported)."""
    import torch

    from progress_model.cache import extract, extraction_mode, resolve_precision
    from progress_model.model import ModelConfig, build_model
    from progress_model.train import resolve_device

    dev = resolve_device(device)
    model = build_model(ModelConfig(backbone=backbone, weights="none")).to(dev)
    precision = resolve_precision("auto", dev)
    s = model.cfg.side
    x = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8)
    with extraction_mode(model, precision):
        extract(model, x, precision, chunk=batch)  # warm-up
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 5 or n < 2 * batch:
            extract(model, x, precision, chunk=batch).cpu()
            n += batch
    return n / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ranks", default="1,2")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--backbone", default="mobilenet_v2")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--samples", type=int, default=8, help="sequences per episode per epoch")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--extract-batch", type=int, default=32)
    ap.add_argument("--num-workers", type=int, default=1, help="decode workers per rank")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return 0

    from progress_model.sample_data import annotated_sample

    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        paths = annotated_sample(Path(tmp) / "s", count=args.episodes, frames=args.frames)
        data = str(paths[0].parent)
        rows = []
        for n in [int(r) for r in args.ranks.split(",")]:
            work = Path(tmp) / f"ranks{n}"
            work.mkdir()
            env = {**os.environ, "OMP_NUM_THREADS": str(max(1, cores // n)), "PYTHONPATH": str(REPO)}
            cmd = [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--standalone",
                "--nproc-per-node",
                str(n),
                __file__,
                "--worker",
                "--data",
                data,
                "--cache",
                str(work / "cache"),
                "--out",
                str(work / "r.json"),
                *[
                    f"--{k.replace('_', '-')}={getattr(args, k)}"
                    for k in ("backbone", "device", "epochs", "samples", "batch_size", "extract_batch", "num_workers")
                ],
            ]
            p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(f"torchrun with {n} ranks failed:\n{p.stderr[-3000:]}")
            rows.append(json.loads((work / "r.json").read_text()))
        os.environ["OMP_NUM_THREADS"] = str(cores)
        bare = bare_forward(args.backbone, args.extract_batch, args.device)
    r0 = rows[0]
    print(
        f"{args.backbone} frozen, {r0['precision']}, device {r0['device']} ({cores} CPU cores), "
        f"{args.episodes} episodes × 3 views, {r0['images']} action images; head: {args.samples} sequences "
        f"per episode per epoch, global batch {args.batch_size}"
    )
    print(f"bare backbone forward, 1 process, batch {args.extract_batch}: {bare:.1f} images/s")
    print("ranks | extraction images/s | vs bare forward | head epoch s | head frames/s | epoch speed-up")
    for r in rows:
        print(
            f"{r['ranks']:5d} | {r['extract_images_per_s']:19.1f} | {r['extract_images_per_s'] / bare:14.0%} | "
            f"{r['epoch_s']:12.3f} | {r['train_frames_per_s']:13.0f} | {r0['epoch_s'] / r['epoch_s']:13.2f}×"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
