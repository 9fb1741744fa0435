"""The gradient all-reduce of `train` under torchrun (distributed.Dist.sum_grads) vs PyTorch's
DistributedDataParallel, on CPU: gloo, 2 ranks (mp.spawn), the head the train loop trains
(default backbone's SPP vectors from the cache, standardiser + PCA 128, 3 views, frame loss 0.5).

Both take the same global batches, each rank its half, through `train.batch_error` and Adam:
"ours" is `train.train_step` (global loss = Σ error / Σ frames over ranks, gradients summed);
"ddp" wraps the head in DDP (gradients averaged, so the loss is scaled by the world size).
Prints the median step time of each (interleaved rounds) and how far each one's weights end from
one process taking the whole batches (max |Δ|, and whether bit-identical).

    nice .venv/bin/python bench/bench_ddp.py [--steps 20] [--rounds 3] [--seq-len 64]
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progress_model.config import ModelConfig, TrainConfig  # noqa: E402
from progress_model.distributed import Dist  # noqa: E402
from progress_model.model import ProgressModel  # noqa: E402
from progress_model.train import make_optimizer, train_step  # noqa: E402

WORLD = 2
FRAME_LOSS = 0.5


_PROTO: list[ProgressModel] = []


def make_model() -> ProgressModel:
    """The same fresh head each call (mobilenet_v2's SPP vectors, PCA 128, 3 views: the defaults;
    dropout 0, as tests/test_train_distributed.py, so that N ranks can match one process)."""
    if not _PROTO:
        torch.manual_seed(0)
        model = ProgressModel(ModelConfig(weights="none", dropout=0.0))  # ranks draw their own masks (README)
        g = torch.Generator().manual_seed(1)
        model.set_feature_pca(torch.randn(model.feat_proj.shape, generator=g) / 100)
        _PROTO.append(model)
    return copy.deepcopy(_PROTO[0])


def batches(args: argparse.Namespace, dim: int, views: int) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """`steps` global batches of 16 sequences (features, progress) of seq-len ± half frames."""
    g = torch.Generator().manual_seed(2)
    out = []
    for _ in range(args.steps):
        batch = []
        for _ in range(16):
            t = int(torch.randint(args.seq_len // 2, args.seq_len * 3 // 2, (), generator=g))
            batch.append((torch.randn(t, views, dim, generator=g).half(), torch.linspace(0, 1, t)))
        out.append(batch)
    return out


def pack(seqs: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, list[int], torch.Tensor, torch.Tensor]:
    lengths = [len(p) for _, p in seqs]
    progress = torch.zeros(len(seqs), max(lengths))
    mask = torch.zeros(len(seqs), max(lengths))
    for i, (_, p) in enumerate(seqs):
        progress[i, : len(p)], mask[i, : len(p)] = p, 1
    return torch.cat([f for f, _ in seqs]), lengths, progress, mask


class Head(torch.nn.Module):
    """DDP hooks forward(): the model's packed head as one."""

    def __init__(self, model: ProgressModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, feats: torch.Tensor, lengths: list[int]) -> Any:
        return self.model.packed_outputs(feats, lengths)


def run_ours(model: ProgressModel, data: list[Any], ddp: Dist) -> tuple[float, float]:
    """(wall, CPU) seconds per step of train.train_step (Dist.sum_grads under DDP)."""
    opt = make_optimizer(model, TrainConfig())
    device = torch.device("cpu")
    t0, c0 = time.perf_counter(), time.process_time()
    for b in data:
        feats, lengths, progress, mask = pack(b[ddp.rank :: ddp.world] if ddp.active else b)
        train_step(model, opt, feats, lengths, progress, mask, device, False, ddp, FRAME_LOSS)
    return (time.perf_counter() - t0) / len(data), (time.process_time() - c0) / len(data)


def run_ddp(model: ProgressModel, data: list[Any], ddp: Dist, broadcast_buffers: bool) -> tuple[float, float]:
    """(wall, CPU) seconds per step of the same step through DistributedDataParallel."""
    from torch.nn.parallel import DistributedDataParallel

    head = DistributedDataParallel(Head(model), broadcast_buffers=broadcast_buffers)
    opt = make_optimizer(model, TrainConfig())
    t0, c0 = time.perf_counter(), time.process_time()
    for b in data:
        feats, lengths, progress, mask = pack(b[ddp.rank :: ddp.world])
        pred, per_frame = head(feats, lengths)
        err = (torch.abs(pred.float() - progress) * mask).sum()
        err = err + FRAME_LOSS * torch.abs(per_frame.float() - progress[mask.bool()]).sum()
        total = ddp.sum(torch.stack([err.detach(), mask.sum()]))
        opt.zero_grad(set_to_none=True)
        (err * ddp.world / total[1]).backward()  # DDP averages over ranks: × world gives the sum
        opt.step()
    return (time.perf_counter() - t0) / len(data), (time.process_time() - c0) / len(data)


def weights(model: ProgressModel) -> dict[str, torch.Tensor]:
    """The trained parameters (the frozen backbone and the fixed maps do not move)."""
    return {k: p.detach().clone() for k, p in model.named_parameters() if p.requires_grad}


def worker(rank: int, args: argparse.Namespace, out: str) -> None:
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(args.port))
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    ddp = Dist(rank, rank, WORLD, True)
    probe = make_model()
    data = batches(args, probe.cfg.feature_dim, len(probe.cfg.cameras))
    times: dict[str, list[tuple[float, float]]] = {"ours": [], "ddp": [], "ddp_no_buffer_broadcast": []}
    final: dict[str, dict[str, torch.Tensor]] = {}
    for r in range(args.rounds):
        if rank == 0:
            print(f"round {r + 1}/{args.rounds}", flush=True)
        for name in times:
            model = make_model().train()
            dist.barrier()
            if name == "ours":
                times[name].append(run_ours(model, data, ddp))
            else:
                times[name].append(run_ddp(model, data, ddp, broadcast_buffers=name == "ddp"))
            final[name] = weights(model)
    if rank == 0:  # a file, not a queue: a pipe's put would block until the parent joins (it never would)
        torch.save({"times": times, "final": final}, out)
    dist.barrier()
    dist.destroy_process_group()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seq-len", type=int, default=64)
    ap.add_argument("--port", type=int, default=29533)
    args = ap.parse_args()
    torch.set_num_threads(1)
    single = make_model().train()
    t_one, c_one = run_ours(single, batches(args, single.cfg.feature_dim, len(single.cfg.cameras)), Dist())
    ref = weights(single)
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "ranks.pt")
        mp.spawn(worker, args=(args, out), nprocs=WORLD, join=True)
        res = torch.load(out)
    print(f"one process, whole batches: {1000 * t_one:.1f} ms/step wall, {1000 * c_one:.1f} ms CPU (1 thread)")
    for name, ts in res["times"].items():
        diff = max(float((res["final"][name][k].float() - ref[k].float()).abs().max()) for k in ref)
        same = all(torch.equal(res["final"][name][k], ref[k]) for k in ref)
        print(
            f"{name:>24}: {1000 * statistics.median(w for w, _ in ts):.1f} ms/step wall, "
            f"{1000 * statistics.median(c for _, c in ts):.1f} ms CPU on rank 0 (medians of {len(ts)} × {args.steps} "
            f"steps, 2 ranks × 1 thread); after {args.steps} steps max |Δw| vs one process {diff:.2e}, "
            f"bit-identical {same}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
