"""torchrun support: the few torch.distributed calls the training loop makes, in one place.

Under `torchrun` (WORLD_SIZE in the environment) `start()` joins the process group — gloo for
CPU tensors, NCCL for CUDA ones — and every helper below is a collective over it. Without
torchrun it returns a one-rank `Dist` whose helpers do nothing, so a plain `train` runs exactly
the single-process code. A collective that fails because another rank died becomes one
ModelError line (the job stops; `train --resume` continues from the last checkpoint).
"""

from __future__ import annotations

import atexit
import functools
import os
import re
import signal
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from mcaptools.errors import McapprogError
from progress_model.errors import ModelError


def under_torchrun() -> bool:
    return "WORLD_SIZE" in os.environ


@dataclass(frozen=True)
class Dist:
    """This process's place in the job: rank `rank` of `world` (1 and inactive without torchrun)."""

    rank: int = 0
    local_rank: int = 0
    world: int = 1
    active: bool = False

    @property
    def main(self) -> bool:
        """Rank 0: the one rank that writes the run directory and prints."""
        return self.rank == 0

    def device(self, device: torch.device) -> torch.device:
        """This rank's device: CUDA index LOCAL_RANK under torchrun (one GPU per rank)."""
        if self.active and device.type == "cuda":
            if self.local_rank >= torch.cuda.device_count():
                raise ModelError(
                    None, f"LOCAL_RANK {self.local_rank} but only {torch.cuda.device_count()} CUDA device(s)"
                )
            torch.cuda.set_device(self.local_rank)
            return torch.device("cuda", self.local_rank)
        return device

    # --- collectives (no-ops on one rank) ---------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except (dist.DistError, RuntimeError) as e:
            _failed()
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            raise ModelError(
                None,
                f"rank {self.rank} of {self.world}: {what} failed, another rank stopped or is unreachable ({first}); "
                "the job stopped: run the same torchrun command with `train --resume RUN_DIR` to continue from the last checkpoint",
            ) from e

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        """Σ over ranks of `t` (a new tensor, on `t`'s device)."""
        if not self.active:
            return t
        out = t.detach().clone()
        self._call("all-reduce", lambda: dist.all_reduce(out, op=dist.ReduceOp.SUM))
        return out

    def sum_grads(self, params: Sequence[torch.nn.Parameter]) -> None:
        """Replace each parameter's gradient with the Σ over ranks (one flat all-reduce per dtype).

        Why this and not torch.nn.parallel.DistributedDataParallel — measured 2026-12-24 with
        bench/bench_ddp.py (CPU, gloo, 2 ranks × 1 thread, the default head then: mobilenet_v2 SPP
        vectors, standardiser + PCA 128, 3 views, frame loss 0.5, dropout 0; global batches of 16
        sequences of ~16 frames, 5 steps × 3 interleaved rounds; a shared 2-core AMD EPYC VM, so
        wall times are noisy and CPU time is the figure): rank 0's CPU per step was 47.7 ms here,
        62.5 ms with DDP as it comes (it re-broadcasts the head's 7.0 M-float fixed-map buffers
        every forward), 41.7 ms with DDP(broadcast_buffers=False); all three end 1.15e-06 from one
        process taking the whole batches (float tolerance, what tests/test_train_distributed.py
        asserts; none is bit-identical). So DDP would buy ~6 ms of a step at best, and it would
        need four things this loop has by construction: a rank with no share of a small last batch
        still joins with zero gradients (DDP wants a forward on every rank, or its Join), the
        per-frame readout is unused at --frame-loss 0 (DDP then needs find_unused_parameters=True,
        a graph walk per step), a non-finite global loss skips the step on every rank alike, and
        the loss is the global Σ error / Σ frames (DDP averages: a × world rescale)."""
        if not self.active:
            return
        for p in params:
            if p.grad is None:  # a rank without sequences this step still joins with zeros
                p.grad = torch.zeros_like(p)
        by_dtype: dict[torch.dtype, list[torch.nn.Parameter]] = {}
        for p in params:
            by_dtype.setdefault(p.grad.dtype, []).append(p)  # type: ignore[union-attr]
        for group in by_dtype.values():
            flat = torch.cat([p.grad.reshape(-1) for p in group])  # type: ignore[union-attr]
            self._call("gradient all-reduce", functools.partial(dist.all_reduce, flat, op=dist.ReduceOp.SUM))
            for p, g in zip(group, flat.split([p.numel() for p in group])):
                p.grad.copy_(g.view_as(p))  # type: ignore[union-attr]

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's `obj` on every rank (picklable)."""
        if not self.active:
            return obj
        box = [obj]
        self._call("broadcast", lambda: dist.broadcast_object_list(box, src=0))
        return box[0]

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's `obj`, in rank order, on every rank."""
        if not self.active:
            return [obj]
        out: list[Any] = [None] * self.world
        self._call("all-gather", lambda: dist.all_gather_object(out, obj))
        return out

    def barrier(self) -> None:
        if self.active:
            self._call("barrier", dist.barrier)

    def on_main[T](self, fn: Callable[[], T]) -> T | None:
        """Run `fn` on rank 0 only; its McapprogError is raised on every rank (so all stop alike)."""
        if not self.active:
            return fn()
        err: tuple[str | None, str] | None = None
        result: T | None = None
        if self.main:
            try:
                result = fn()
            except McapprogError as e:
                err = (e.path, e.cause)
        err = self.broadcast(err)
        if err is not None:
            raise ModelError(*err)
        return result


_STARTED: Dist | None = None
# More ranks than any job has; a bigger WORLD_SIZE would also size per-rank lists (shard_of, gather).
MAX_WORLD = 1 << 20


def job_env(env: Mapping[str, str]) -> tuple[int, int, int]:
    """(RANK, LOCAL_RANK, WORLD_SIZE) of a torchrun environment, checked before joining: one that
    cannot form a job (RANK outside [0, WORLD_SIZE), LOCAL_RANK above RANK or outside
    LOCAL_WORLD_SIZE, a bad MASTER_PORT, a non-number) would wait for torch's 30-minute store
    timeout or fail deep in its C++ layer; here it is one ModelError line."""

    def number(name: str, lo: int, hi: int, default: str | None = None, rule: str = "") -> int:
        text = env.get(name, default)
        if text is None:
            raise ModelError(None, f"WORLD_SIZE is set but {name} is not; launch with torchrun")
        if not re.fullmatch(r"[0-9]{1,9}", text) or not lo <= int(text) <= hi:
            shown = text if len(text) <= 24 else text[:24] + "…"
            raise ModelError(
                None, f"bad torchrun environment: {name}={shown!r} must be an integer in [{lo}, {hi}]{rule}"
            )
        return int(text)

    world = number("WORLD_SIZE", 1, MAX_WORLD)
    rank = number("RANK", 0, world - 1, rule=f" (below WORLD_SIZE={world})")
    local_world = number("LOCAL_WORLD_SIZE", 1, world, str(world), f" (at most WORLD_SIZE={world})")
    local_rank = number("LOCAL_RANK", 0, min(rank, local_world - 1), "0", " (at most RANK, below LOCAL_WORLD_SIZE)")
    if "MASTER_PORT" in env:
        number("MASTER_PORT", 1, 65535)
    return rank, local_rank, world


def start() -> Dist:
    """Join the torchrun job (once per process), or a one-rank Dist without torchrun."""
    global _STARTED
    if not under_torchrun():
        return Dist()
    if _STARTED is not None:
        return _STARTED
    rank, local_rank, world = job_env(os.environ)
    if not dist.is_initialized():
        # one group, two backends: collectives on CPU tensors go through gloo, CUDA ones through NCCL
        backend = "cpu:gloo,cuda:nccl" if torch.cuda.is_available() and dist.is_nccl_available() else "gloo"
        try:
            dist.init_process_group(backend)
        except (dist.DistError, RuntimeError, ValueError) as e:
            raise ModelError(None, f"rank {rank}: cannot join the torchrun job ({str(e).strip()[:200]})") from e
        atexit.register(_leave)
    _STARTED = Dist(rank, local_rank, world, True)
    signal.signal(signal.SIGTERM, _stopped_by_torchrun)
    return _STARTED


_BROKEN = False  # a collective failed: the group cannot be shut down cleanly


def _failed() -> None:
    """After a failed collective: the next SIGTERM (torchrun's) just ends the process."""
    global _BROKEN
    _BROKEN = True
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _leave() -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # on the way out a SIGTERM just ends the process
    if dist.is_initialized() and not _BROKEN:
        dist.destroy_process_group()


def finish() -> None:
    """End a torchrun worker whose job succeeded: the ranks meet, the group is destroyed, and the
    process exits now. Left to interpreter finalization, gloo's worker threads can abort a finished
    rank (SIGABRT, "terminate called without an active exception"; seen twice in CI here, the crash
    of pytorch/pytorch#179291), and torchrun then reports a complete run as a failed job."""
    if _STARTED is None or not dist.is_initialized():
        return
    _STARTED.barrier()
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    dist.destroy_process_group()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _stopped_by_torchrun(signum: int, frame: Any) -> None:
    """torchrun ends the other workers with SIGTERM when one fails: say so, in one line (a
    checkpoint being written is abandoned by its atomic write, the last one stays)."""
    _failed()
    me = _STARTED or Dist()
    raise ModelError(
        None,
        f"rank {me.rank} of {me.world}: stopped by torchrun (SIGTERM), most likely because another rank failed "
        "(its report follows); the last checkpoint is kept: run the same torchrun command with "
        "`train --resume RUN_DIR` to continue",
    )


def shard_of[T](items: Sequence[T], weights: Sequence[int], rank: int, world: int) -> list[T]:
    """This rank's share of `items`: a deterministic split balancing the summed `weights`
    (heaviest first to the least-loaded rank; ties to the lower rank, then in item order)."""
    if world <= 1:
        return list(items)
    load = [0] * world
    mine: list[int] = []
    for i in sorted(range(len(items)), key=lambda i: (-weights[i], i)):
        r = min(range(world), key=lambda r: (load[r], r))
        load[r] += weights[i]
        if r == rank:
            mine.append(i)
    return [items[i] for i in sorted(mine)]
