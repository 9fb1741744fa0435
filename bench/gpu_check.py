"""The GPU path in one short run: extraction vs a bare backbone forward, head speed, finetune vs frozen.

    bash bench/gpu_check.sh            # on a GPU machine: ≤ 8 minutes on one GPU (H100 class)
    bash bench/gpu_check.sh --tiny     # anywhere: the same steps on the tiny backbone (the suite runs it)

1. Data: the learning benchmark's hard profile (all six tasks, `--episodes` each, 0.6 length).
2. Extraction: `fill_cache` over every action frame of every view (decode workers, pinned memory,
   bf16 + channels_last on CUDA) against a bare forward of the backbone + SPP on the same number of
   frames already on the device, in batches of the same size: images/s of each and their ratio
   (goal ≥ 0.7: decoding and the cache must not starve the GPU).
3. Head: the default recipe from the cache (frozen backbone); its frames/s from metrics.jsonl.
4. `--finetune` (the whole backbone trained with the head, segments capped at `--max-len` frames)
   against that frozen run: whole-video MAE on the same test split, and the time each took.
Prints one line per figure and a JSON summary at the end (written to ROOT/gpu_check.json).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcaptools.contract import TASKS  # noqa: E402
from progress_model.config import TrainConfig  # noqa: E402
from progress_model.sample_data import annotated_tasks  # noqa: E402


def bare_forward(model: Any, n: int, batch: int, precision: str, device: Any) -> float:
    """Images/s of the backbone + SPP alone on `n` frames already on the device (no decode, no cache)."""
    import torch

    from progress_model.cache import extract, extraction_mode

    size = model.cfg.side
    x = torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8, device=device)
    with torch.no_grad(), extraction_mode(model, precision):
        extract(model, x, precision, chunk=batch)  # warm-up (cudnn autotune, allocator)
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(max(1, n // batch)):
            extract(model, x, precision, chunk=batch)
        if device.type == "cuda":
            torch.cuda.synchronize()
    return max(1, n // batch) * batch / (time.perf_counter() - t0)


def whole_mae(run_dir: Path) -> float:
    res = json.loads((run_dir / "eval" / "results.json").read_text())
    return float(res["summaries"][run_dir.name]["frame_weighted"]["whole"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="tiny backbone, 2 tasks, short episodes (CPU, seconds)")
    ap.add_argument("--episodes", type=int, default=6, help="episodes per task")
    ap.add_argument("--epochs", type=int, default=8, help="epochs of each training run")
    ap.add_argument("--max-len", type=int, default=64, help="finetune: frames per training sequence")
    ap.add_argument("--data", type=Path, help="annotated episodes to use instead of generating them")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1] / ".cache" / "gpu-check")
    args = ap.parse_args()

    import torch

    from progress_model.cache import resolve_precision
    from progress_model.dataset import find_episodes
    from progress_model.features import fill_cache
    from progress_model.model import build_model
    from progress_model.runs import resolve_device
    from progress_model.train import train

    t_all = time.perf_counter()
    tasks = ["cabinet", "wash_pan"] if args.tiny else list(TASKS)
    kw: dict[str, Any] = {"frames": 100} if args.tiny else {"frame_scale": 0.6}
    data = args.data or args.root / ("data-tiny" if args.tiny else f"data-{args.episodes}")
    paths = (
        list(data.rglob("*.mcap"))
        if args.data
        else annotated_tasks(data, tasks, args.episodes, hard=True, sensor_noise=8.0, **kw)
    )
    device = resolve_device("auto")
    print(
        f"device {device} ({torch.cuda.get_device_name(device) if device.type == 'cuda' else 'cpu'}), {len(paths)} episodes"
    )
    base: dict[str, Any] = {"data": [str(data)], "num_workers": 0 if args.tiny else 6, "epochs": args.epochs}
    if args.tiny:
        base.update(backbone="tiny", weights="none", samples_per_episode=4, plot_episodes=0, audit=False)
    cfg = TrainConfig.from_flat(**base)
    model = build_model(cfg.model).to(device)
    precision = resolve_precision(cfg.precision, device)
    batch = 256 if device.type == "cuda" else cfg.extract_batch

    # 2. extraction through the project's path, into a fresh cache, vs the bare forward
    cache = args.root / "features"
    shutil.rmtree(cache, ignore_errors=True)
    refs = find_episodes([str(data)], cfg.model.cameras)
    t0 = time.perf_counter()
    n = fill_cache(model, refs, cfg.model.cameras, cache, precision, batch_size=batch, num_workers=cfg.num_workers)
    if device.type == "cuda":
        torch.cuda.synchronize()
    ext_ips = n / (time.perf_counter() - t0)
    bare_ips = bare_forward(model, n, batch, precision, device)
    out: dict[str, Any] = {
        "device": str(device),
        "precision": precision,
        "images": n,
        "extraction_images_per_s": round(ext_ips, 1),
        "bare_forward_images_per_s": round(bare_ips, 1),
        "extraction_vs_bare": round(ext_ips / bare_ips, 3),
    }
    print(
        f"extraction {ext_ips:.0f} images/s, bare forward {bare_ips:.0f} images/s: {ext_ips / bare_ips:.2f}× (goal ≥ 0.70)"
    )

    # 3-4. the frozen default (head from the cache), then the whole backbone finetuned
    for name, extra in (("frozen", {}), ("finetune", {"finetune": True, "max_len": args.max_len})):
        t0 = time.perf_counter()
        run = train(
            TrainConfig.from_flat(**base, **extra, run_dir=str(args.root / name), cache_dir=str(cache)),
            overwrite=True,
        )
        secs = time.perf_counter() - t0
        metrics = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
        fps = sum(m["frames_per_s"] for m in metrics) / len(metrics)
        out[name] = {"seconds": round(secs, 1), "frames_per_s": round(fps, 1), "whole": whole_mae(run)}
        print(f"{name}: {secs:.0f} s, {fps:.0f} frames/s (training), test whole MAE {out[name]['whole']:.2f}")
    out["seconds"] = round(time.perf_counter() - t_all, 1)
    (args.root / "gpu_check.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
