"""What partial fine-tuning would cost on this machine: MobileNetV2's blocks above a cut, forward +
backward, on cached intermediate maps (the issue's "cache block 13's 96×14×14 map, train the blocks
above with the head"), against the frozen network's forward (what extraction pays once per image).

The head trains at ~1,700–1,800 frames/s on the learning benchmark (3 views: ~5,200 view-frames/s;
bench/bench_learning.py's metrics.jsonl). A partial fine-tune would run the blocks above the cut for
every view-frame of every training sequence, every epoch.

    .venv/bin/python bench/bench_partial_finetune.py [--seconds 8] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import torch
import torchvision


def rate(step, n: int, seconds: float) -> float:
    step()  # warm-up
    t, done = time.perf_counter(), 0
    while time.perf_counter() - t < seconds:
        step()
        done += n
    return done / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    net = torchvision.models.mobilenet_v2().features.to(memory_format=torch.channels_last)
    # cut → the map cached below it: block 14 takes block 13's 96×14×14, block 15 block 14's 160×7×7
    for cut, shape in ((14, (96, 14, 14)), (15, (160, 7, 7))):
        top = net[cut:]
        x = torch.randn(args.batch, *shape).contiguous(memory_format=torch.channels_last)
        for bf16 in (False, True):

            def step(top=top, x=x, bf16=bf16) -> None:
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    y = top(x).float().mean()
                y.backward()

            r = rate(step, args.batch, args.seconds)
            print(
                f"blocks {cut}-18 on cached {shape}, {'bf16' if bf16 else 'fp32'}: forward+backward {r:.0f} view-frames/s"
            )
    x = torch.randn(32, 3, 224, 224).contiguous(memory_format=torch.channels_last)
    net.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        r = rate(lambda: net(x), 32, args.seconds)
    print(f"whole network, frozen forward at 224², bf16: {r:.0f} images/s")


if __name__ == "__main__":
    main()
