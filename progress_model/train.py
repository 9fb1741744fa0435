"""Training: L1 on per-frame progress (+ the per-frame readout loss), Adam at `TrainConfig.lr` (default 1e-3, cosine).

    run_dir/
      config.json     TrainConfig + ModelConfig (every knob)
      split.json      train / val / test episode paths
      metrics.jsonl   one line per epoch
      last.pt         model + optimizer + RNG states + epoch (for --resume)
      best.pt         model of the epoch with the best validation score
      eval/           test-split tables, plots, results.json (end of training)

A frozen backbone (default) trains from the feature cache: features are computed
once per frame (cache.py) and each epoch trains only the head. `--finetune`, or
`--no-cache`, decodes and runs the backbone on every step instead.

Under torchrun (distributed.py) it is data-parallel: every rank draws the same global batches,
trains on its share of each, and the gradients are summed, so N ranks take the steps one process
takes with the same --batch-size; rank 0 alone writes the run directory. Lines marked `# DDP:`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from mcaptools.atomic import remove_stale_temps
from progress_model import runs as ck
from progress_model.config import TrainConfig
from progress_model.distributed import Dist, start as start_distributed
from progress_model.errors import ModelError
from progress_model.dataset import (
    EpisodeRef,
    SequenceDataset,
    find_training_episodes,
    identity_collate,
    load_split,
    loader_options,
    make_split,
    sample_indices,
    select,
)
from progress_model.model import ProgressModel, build_model
from progress_model.runs import resolve_device


# --- setup helpers ----------------------------------------------------------------------------


def seed_everything(seed: int, device: torch.device) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)


def rng_state(np_rng: np.random.Generator) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np_rng.bit_generator.state, "python": random.getstate()}


def set_rng_state(state: dict[str, Any], np_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    np_rng.bit_generator.state = state["numpy"]
    random.setstate(state["python"])


def prepare_run_dir(run_dir: Path, overwrite: bool, held: contextlib.ExitStack | None = None) -> None:
    """A fresh run dir, marked as one, locked into `held` (ck.lock_run_dir). An existing non-empty
    folder is reused only if it is a run (its marker): with --overwrite, or without one when it
    holds no checkpoint (a run that failed before its first epoch). Only the files a run writes
    are removed, after the lock is taken (never under a train that is still running)."""
    held = held if held is not None else contextlib.ExitStack()
    if run_dir.exists() and not run_dir.is_dir():
        raise ModelError(run_dir, "exists and is not a folder")
    reuse = run_dir.is_dir() and any(run_dir.iterdir())
    if reuse:
        if not ck.is_run_dir(run_dir):
            raise ModelError(
                run_dir,
                f"not an mcapprog run directory (no {ck.RUN_MARKER}); refusing to overwrite it: choose a new --run-dir",
            )
        if ck.has_checkpoint(run_dir) and not overwrite:
            raise ModelError(run_dir, "run directory exists; pass --resume to continue it or --overwrite to replace it")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ModelError(run_dir, f"cannot create the run directory: {e.strerror or e}") from e
    held.enter_context(ck.lock_run_dir(run_dir))
    if reuse:
        ck.remove_run_files(run_dir)
    ck.mark_run_dir(run_dir)


def _trim_metrics(run_dir: Path, epochs_done: int) -> None:
    """Drop metric lines of epochs after the checkpoint (a kill can leave one)."""
    path = run_dir / ck.METRICS_FILE
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["epoch"] <= epochs_done]
    path.write_text("".join(ln + "\n" for ln in keep))


def _append_metrics(run_dir: Path, record: dict[str, Any]) -> None:
    with open(run_dir / ck.METRICS_FILE, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _all_finite(model: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


# --- the run ----------------------------------------------------------------------------------


@dataclass
class Data:
    """The episodes of each split and where the head's inputs come from."""

    train: list[EpisodeRef]
    val: list[EpisodeRef]
    test: list[EpisodeRef]
    mode: str  # "features" (cached SPP vectors) | "frames" (decode + backbone each step)
    sources: dict[str, Any]  # split → FeatureSource
    precision: str


def build_data(
    cfg: TrainConfig,
    model: ProgressModel,
    split: dict[str, Any],
    refs: Sequence[EpisodeRef],
    device: torch.device,
    console: Any,
    ddp: Dist | None = None,
) -> Data:
    from progress_model.cache import resolve_precision
    from progress_model.features import ComputedFeatures, fill_cache, filled_cache_source

    ddp = ddp or Dist()

    parts = {name: select(refs, split[name]) for name in ("train", "val", "test")}
    precision = resolve_precision(cfg.precision, device)
    if not cfg.finetune and cfg.cache:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        all_refs = parts["train"] + parts["val"] + parts["test"]
        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=True,
            disable=not console.is_terminal or not ddp.main,
        ) as bar:
            task = bar.add_task("caching features", total=None)
            fill_cache(  # DDP: each rank fills its share of the (episode, camera) entries, then all wait
                model,
                all_refs,
                cfg.cameras,
                cfg.cache_dir,
                precision,
                batch_size=cfg.extract_batch,
                num_workers=cfg.num_workers,
                on_batch=lambda done, total: bar.update(task, completed=done, total=total),
                ddp=ddp,
            )
        sources: dict[str, Any] = {
            name: filled_cache_source(model, rs, cfg.cameras, cfg.cache_dir, precision) for name, rs in parts.items()
        }
        mode = "features"
    else:
        eval_precision = precision if not cfg.finetune else ("bf16" if device.type == "cuda" else "fp32")
        sources = {
            name: ComputedFeatures(model, rs, cfg.cameras, eval_precision, cfg.extract_batch, cfg.num_workers)
            for name, rs in parts.items()
        }
        mode = "frames"
    return Data(parts["train"], parts["val"], parts["test"], mode, sources, precision)


def make_optimizer(model: ProgressModel, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam over the trainable parameters; the fused kernel (deterministic, ~1.4× faster on CPU)."""
    return torch.optim.Adam(
        [p for p in model.parameters() if p.requires_grad],
        lr=cfg.lr,
        betas=(cfg.beta1, cfg.beta2),
        weight_decay=cfg.weight_decay,
        fused=True,
    )


def lr_at(cfg: TrainConfig, step: int, total_steps: int) -> float:
    """The learning rate of step `step` (0-based) of `total_steps`: linear warm-up, then cosine or flat."""
    lr = cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps > 0 else cfg.lr
    if cfg.lr_schedule == "cosine":
        lr *= 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / max(total_steps, 1)))
    return lr


def steps_per_epoch(cfg: TrainConfig, n_train: int) -> int:
    return math.ceil(n_train * cfg.samples_per_episode / cfg.batch_size)


def cached_batch(source: Any, refs: Sequence[EpisodeRef], batch: Sequence[tuple[int, np.ndarray]]) -> dict[str, Any]:
    """A packed training batch from the feature cache: {"feats": (ΣT, V, F), "lengths", "progress", "mask"}."""
    from progress_model.dataset import pad_labels

    progress, mask = pad_labels([refs[e].labels(idx) for e, idx in batch])
    feats = torch.cat([source.get(e, idx) for e, idx in batch])
    return {"feats": feats, "lengths": [len(idx) for _, idx in batch], "progress": progress, "mask": mask}


def frames_batch_features(
    model: ProgressModel, frames: torch.Tensor, precision: str, device: torch.device
) -> torch.Tensor:
    """Packed frames (ΣT, V, 3, S, S) → SPP vectors (ΣT, V, F): frozen like the cache, or with gradients."""
    from progress_model.cache import extract, set_channels_last

    n, v = frames.shape[:2]
    flat = frames.flatten(0, 1)
    if model.frozen:  # recomputed each step, at the precision the cache would use
        set_channels_last(model.backbone, precision == "bf16")
        try:
            return extract(model, flat, precision).view(n, v, -1)
        finally:
            set_channels_last(model.backbone, False)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
        return model.features(flat.to(device)).view(n, v, -1)


def batch_error(
    model: ProgressModel,
    feats: torch.Tensor,
    lengths: list[int],
    progress: torch.Tensor,
    mask: torch.Tensor,
    device: torch.device,
    bf16: bool | None = None,
    frame_loss: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Σ absolute error, frames) of a packed batch: the LSTM's masked L1 plus `frame_loss` × the
    per-frame readout's (`ProgressModel.frame_out`); the loss is their ratio."""
    progress, mask = progress.to(device), mask.to(device)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda" if bf16 is None else bf16):
        pred, per_frame = model.packed_outputs(feats.to(device), lengths)
    m = mask.float()  # not pred's dtype: a bf16 sum of the mask rounds the frame count
    err = (torch.abs(pred.float() - progress) * m).sum()
    if frame_loss:
        # mask is a prefix per row, so its row-major selection is the packed frame order
        err = err + frame_loss * torch.abs(per_frame.float() - progress[mask.bool()]).sum()
    return err, m.sum()


def train_step(
    model: ProgressModel,
    opt: torch.optim.Optimizer,
    feats: torch.Tensor,
    lengths: list[int],
    progress: torch.Tensor,
    mask: torch.Tensor,
    device: torch.device,
    bf16: bool | None = None,
    ddp: Dist | None = None,
    frame_loss: float = 0.0,
) -> torch.Tensor:
    """One Adam step of the batch loss (`batch_error`); returns the loss (its finiteness is the caller's).

    Under DDP this rank holds a share of the global batch: the loss is the global one (Σ of every
    rank's error / Σ of their frames) and the gradients are summed over ranks, so the step equals
    one process's step on the whole batch.
    bf16: autocast the head (default: on CUDA). On CPUs with native bf16 (AMX) the FC 512s run
    1.4–2× faster so (measured: 645 → 920–1030 frames/s of head training on the learning benchmark).
    """
    err = frames = torch.zeros((), device=device)
    if lengths:  # DDP: a last global batch smaller than the world leaves some rank no sequence
        err, frames = batch_error(model, feats, lengths, progress, mask, device, bf16, frame_loss)
    dist = ddp if ddp is not None and ddp.active else None
    total = torch.stack([err.detach(), frames.detach()])
    if dist is not None:
        total = dist.sum(total)
    n = total[1].clamp_min(1.0)
    loss = total[0] / n
    if torch.isfinite(loss):  # under DDP the same verdict on every rank
        opt.zero_grad(set_to_none=True)
        if lengths:
            (err / n).backward()
        if dist is not None:
            dist.sum_grads([p for g in opt.param_groups for p in g["params"]])
        opt.step()
    return loss


def val_score(model: ProgressModel, refs: Sequence[EpisodeRef], source: Any) -> dict[str, float]:
    """Mean of whole-video and pooled-quartile MAE (%) on the validation split."""
    from progress_model.evaluate import evaluate, summarize
    from progress_model.features import predict_video

    model.eval()
    s = summarize(evaluate(lambda ep, fr: predict_video(model, source, ep, fr), refs))["frame_weighted"]
    return {"whole": s["whole"], "quartiles": s["quartiles"], "score": (s["whole"] + s["quartiles"]) / 2}


def train(
    cfg: TrainConfig,
    resume: bool = False,
    overwrite: bool = False,
    overrides: dict[str, Any] | None = None,
    console: Any = None,
) -> Path:
    """Train (or resume) a run; returns the run directory. Raises ModelError on bad input or NaN loss.

    The run directory is locked (ck.lock_run_dir) from before its first write to the end: a second
    train or resume of it meanwhile fails in one line."""
    with contextlib.ExitStack() as held:
        return _train(cfg, resume, overwrite, overrides, console, held)


def check_resumable(run_dir: Path, stored: dict[str, Any], ckpt: dict[str, Any]) -> None:
    """config.json must still describe the run last.pt holds (only RESUMABLE fields may change on
    resume): an edited config (cameras, backbone, …) would train one model and save another's
    config over the good last.pt, one nothing can load. Checked before anything is written."""
    from progress_model.config import RESUMABLE

    pairs = [("model", ckpt.get("model_config"))]
    if "train_config" in ckpt:
        pairs.append(("train", ckpt["train_config"]))
    for part, theirs in pairs:
        theirs = json.loads(json.dumps(theirs))  # as config.json holds it: tuples are lists there
        ours = stored.get(part)
        if not isinstance(ours, dict) or not isinstance(theirs, dict):
            raise ModelError(run_dir / ck.CONFIG_FILE, f"has no {part} config to check against {ck.LAST}")
        free = set(RESUMABLE) if part == "train" else set()
        changed = sorted(k for k in {*ours, *theirs} - free if ours.get(k) != theirs.get(k))
        if changed:
            k = changed[0]
            raise ModelError(
                run_dir / ck.CONFIG_FILE,
                f"edited since {ck.LAST} was written ({part} {k}: {ours.get(k)!r} here, {theirs.get(k)!r} in {ck.LAST}"
                f"{f'; also {len(changed) - 1} more' if len(changed) > 1 else ''}); nothing written: restore it, "
                "or start a new run (only the options `train --help` lists for --resume may change)",
            )


def _train(
    cfg: TrainConfig,
    resume: bool,
    overwrite: bool,
    overrides: dict[str, Any] | None,
    console: Any,
    held: contextlib.ExitStack,
) -> Path:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = console or Console(stderr=True, soft_wrap=True)
    ddp = start_distributed()  # DDP: under torchrun, join the job; else one rank, every ddp call a no-op
    run_dir = Path(cfg.run_dir)
    ckpt: dict[str, Any] | None = None
    stored: dict[str, Any] = {}
    if resume:
        if not (run_dir / ck.CONFIG_FILE).is_file():
            raise ModelError(run_dir, "nothing to resume (no config.json)")
        ddp.on_main(lambda: held.enter_context(ck.lock_run_dir(run_dir)))  # DDP: rank 0 holds it for all
        stored = ck.read_json(run_dir / ck.CONFIG_FILE)
        cfg = TrainConfig.from_dict(stored["train"])
        for k, v in (overrides or {}).items():  # what may change on resume (cli.RESUMABLE)
            setattr(cfg, k, v)
        cfg.validate()
        ckpt = ck.load_checkpoint(run_dir / ck.LAST)
        check_resumable(run_dir, stored, ckpt)
        ddp.on_main(lambda: remove_stale_temps(run_dir))
    else:
        if not cfg.data:
            raise ModelError(None, "no training data given (--data FOLDER)")
        cfg.validate()
        cfg.data = [os.path.abspath(p) for p in cfg.data]
        if cfg.cache_dir:
            cfg.cache_dir = os.path.abspath(cfg.cache_dir)
        ddp.on_main(lambda: prepare_run_dir(run_dir, overwrite, held))  # DDP: rank 0 writes; its error stops all
    device = ddp.device(resolve_device(cfg.device))  # DDP: cuda:LOCAL_RANK
    seed_everything(cfg.seed, device)
    np_rng = np.random.default_rng(cfg.seed)
    mcfg = cfg.model_config()

    refs = find_training_episodes(cfg.data, cfg.cameras)
    if resume:  # checked like a --split-file: it may have been edited, or episodes removed since
        split = load_split(run_dir / ck.SPLIT_FILE, refs)
    elif cfg.split_file:
        split = load_split(cfg.split_file, refs)
    else:
        split = make_split(refs, cfg.seed, cfg.val_fraction, cfg.test_fraction)
    if not split["train"]:
        raise ModelError(run_dir, "the split has no training episodes")
    from progress_model.cache import resolve_precision

    precision = resolve_precision(cfg.precision, device)  # as build_data resolves it
    was = stored.get("provenance", {}).get("precision")  # None: a run from before provenance
    if resume and was is not None and was != precision:
        raise ModelError(
            run_dir,
            f"--device {cfg.device} computes features in {precision}, the run's were {was}: "
            f"resume on a device with {was} (or start a new run)",
        )
    digests = {r.path: r.image_digest for part in ("train", "val", "test") for r in select(refs, split[part])}
    config_json: dict[str, Any] = {
        "train": cfg.to_dict(),
        "model": mcfg.to_dict(),
        "provenance": ck.provenance(device, precision, cfg.cache_dir, digests),
    }
    if ddp.active or "world_size" in stored:  # DDP: the (last) job's rank count
        config_json["world_size"] = ddp.world
    if ddp.main:
        ck.write_json(run_dir / ck.CONFIG_FILE, config_json)  # resume: what changed (cli.RESUMABLE), this job
    if not resume and ddp.main:
        ck.write_json(run_dir / ck.SPLIT_FILE, split)

    model = build_model(mcfg) if ckpt is None else ck.model_from_checkpoint(ckpt, run_dir / ck.LAST)
    model.to(device)
    opt = make_optimizer(model, cfg)
    start_epoch, step, best, since_best = 0, 0, math.inf, 0
    if ckpt is not None:
        try:
            opt.load_state_dict(ckpt["optimizer"])
        except (KeyError, ValueError) as e:
            raise ModelError(run_dir / ck.LAST, f"optimizer state does not fit ({e})") from e
        for group in opt.param_groups:
            group["lr"] = cfg.lr
        start_epoch, step, best = int(ckpt["epoch"]), int(ckpt["step"]), float(ckpt["best_score"])
        since_best = int(ckpt.get("since_best", 0))
        if ddp.main:
            _trim_metrics(run_dir, start_epoch)

    data = build_data(cfg, model, split, refs, device, console, ddp)
    if ckpt is None and (mcfg.normalize or mcfg.pca):
        from progress_model.config import PCA_FRAMES
        from progress_model.features import FeatureSource, PickedFeatures, feature_pca, feature_stats, frame_picks

        source: FeatureSource
        if data.mode == "features":  # cached: every frame for the statistics, capped for the projection
            source = data.sources["train"]
            stats_picks, pca_picks = frame_picks(data.train), frame_picks(data.train, total=PCA_FRAMES)
        else:  # recomputed features: an extraction per pass, so a few frames, computed once for both
            stats_picks = pca_picks = frame_picks(data.train, 32, PCA_FRAMES)
            source = PickedFeatures(data.sources["train"], pca_picks)
        if mcfg.normalize:
            model.set_feature_stats(*feature_stats(source, stats_picks))
        if mcfg.pca:
            dirs = model.feat_proj.shape[-1]
            model.set_feature_pca(feature_pca(source, pca_picks, model.feat_shift, model.feat_scale, dirs))
    total_steps = cfg.epochs * steps_per_epoch(cfg, len(data.train))
    if ckpt is not None:
        set_rng_state(ckpt["rng"], np_rng)  # after cache filling, which draws no random numbers
    if ddp.active:  # DDP: each rank its own dropout stream (the sampling stream np_rng is shared)
        ranks = ckpt["rng"].get("torch_ranks", []) if ckpt is not None else []
        if ddp.rank < len(ranks):
            torch.set_rng_state(ranks[ddp.rank])
        else:
            torch.manual_seed(cfg.seed * 1_000_003 + 7919 * ddp.rank + start_epoch)
    sampling = cfg.sampling()

    def save(name: str, epoch: int, with_state: bool, torch_ranks: list[torch.Tensor] | None = None) -> None:
        payload: dict[str, Any] = {
            "model_config": mcfg.to_dict(),
            "train_config": cfg.to_dict(),
            "model": model.state_dict(),
            "epoch": epoch,
            "step": step,
            "best_score": best,
            "since_best": since_best,
        }
        if with_state:
            payload["optimizer"] = opt.state_dict()
            payload["rng"] = rng_state(np_rng)
            if ddp.active:
                payload["rng"]["torch_ranks"] = torch_ranks
        ck.save_checkpoint(run_dir / name, payload)

    def nan_stop(epoch: int, what: str) -> ModelError:
        kept = (
            f"kept last good checkpoint {run_dir / ck.LAST} (epoch {int(ck.load_checkpoint(run_dir / ck.LAST)['epoch'])})"
            if (run_dir / ck.LAST).is_file()
            else "no checkpoint had been written yet"
        )
        return ModelError(run_dir, f"{what} in epoch {epoch + 1} (lr {cfg.lr:g}): training stopped; {kept}")

    columns = (
        TextColumn("epoch {task.fields[epoch]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}"),  # "–" until the first step ends (not "nan")
        TextColumn("{task.fields[fps]:.0f} frames/s"),
        TimeElapsedColumn(),
    )
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        t0 = time.perf_counter()
        order = np_rng.permutation(np.repeat(np.arange(len(data.train)), cfg.samples_per_episode))
        seqs = [(int(e), sample_indices(np_rng, data.train[e], sampling)) for e in order]
        batches = [seqs[i : i + cfg.batch_size] for i in range(0, len(seqs), cfg.batch_size)]
        if ddp.active:  # DDP: every rank drew the same global batches; each takes its share of each
            batches = [b[ddp.rank :: ddp.world] for b in batches]
        if data.mode == "frames":
            mine = [s for b in batches for s in b]
            ends = np.cumsum([len(b) for b in batches])
            loader = DataLoader(
                SequenceDataset(data.train, cfg.cameras, mcfg.input_size, mine),
                batch_sampler=[list(range(e - len(b), e)) for b, e in zip(batches, ends) if b],
                collate_fn=identity_collate,
                **loader_options(cfg.num_workers),
                generator=torch.Generator().manual_seed(int(np_rng.integers(2**62))),
            )
            inputs: Any = iter(loader)
        losses: list[float] = []
        n_frames = 0
        with Progress(
            *columns, console=console, transient=True, disable=not console.is_terminal or not ddp.main
        ) as bar:
            task = bar.add_task("train", total=len(batches), epoch=f"{epoch + 1}/{cfg.epochs}", loss="–", fps=0.0)
            for batch in batches:
                b: dict[str, Any]
                if not batch:  # DDP: no share of a small last batch; the step still joins the all-reduce
                    b = {
                        "feats": torch.zeros(0),
                        "lengths": [],
                        "progress": torch.zeros(0, 0),
                        "mask": torch.zeros(0, 0),
                    }
                elif data.mode == "features":
                    b = cached_batch(data.sources["train"], data.train, batch)
                else:
                    b = next(inputs)
                    b["feats"] = frames_batch_features(model, b["frames"], data.precision, device)
                    b["lengths"] = b["lengths"].tolist()
                for group in opt.param_groups:
                    group["lr"] = lr_at(cfg, step, total_steps)
                loss = train_step(
                    model,
                    opt,
                    b["feats"],
                    b["lengths"],
                    b["progress"],
                    b["mask"],
                    device,
                    data.precision == "bf16",
                    ddp,
                    cfg.frame_loss,
                )
                if not torch.isfinite(loss):
                    raise nan_stop(epoch, f"loss became {loss.item()} at step {step + 1}")
                step += 1
                losses.append(loss.item())
                n_frames += int(b["mask"].sum())
                bar.update(task, advance=1, loss=f"{np.mean(losses):.4f}", fps=n_frames / (time.perf_counter() - t0))
        train_time = time.perf_counter() - t0
        train_loss = float(np.mean(losses)) if losses else float("nan")
        if ddp.active:  # DDP: the job's frames and its slowest rank's time
            n_frames = int(ddp.sum(torch.tensor(n_frames)))
            train_time = max(ddp.gather(train_time))
        if not _all_finite(model):
            raise nan_stop(epoch, "weights became non-finite")
        val = ddp.on_main(lambda: val_score(model, data.val, data.sources["val"]) if data.val else None)
        val = ddp.broadcast(val)  # DDP: rank 0 validates; every rank takes the same early-stop decision
        score = val["score"] if val else train_loss * 100
        if not math.isfinite(score):
            raise nan_stop(epoch, "validation score became NaN")
        is_best = score < best
        since_best = 0 if is_best else since_best + 1
        stop = bool(val) and cfg.patience > 0 and since_best >= cfg.patience
        record = {
            "epoch": epoch + 1,
            "step": step,
            "train_loss": train_loss,
            "val": val,
            "score": score,
            "best": is_best,
            "frames_per_s": n_frames / max(train_time, 1e-9),
            "seconds": round(train_time, 3),
            "lr": lr_at(cfg, step - 1, total_steps),
            "early_stop": stop,
        }
        torch_ranks = ddp.gather(torch.get_rng_state()) if ddp.active else None  # DDP: every rank's dropout stream
        if is_best:
            best = score
        if not ddp.main:  # DDP: only rank 0 writes and prints
            if stop:
                break
            continue
        # metrics, best.pt, then last.pt: a kill anywhere in between replays this epoch on resume
        _append_metrics(run_dir, record)
        if is_best:
            save(ck.BEST, epoch + 1, with_state=False)
        save(ck.LAST, epoch + 1, with_state=True, torch_ranks=torch_ranks)
        val_txt = f" val MAE whole {val['whole']:.2f}% quartiles {val['quartiles']:.2f}%" if val else ""
        console.print(
            f"epoch {epoch + 1}/{cfg.epochs} loss {train_loss:.4f}{val_txt}"
            f"{' (best)' if is_best else ''} {record['frames_per_s']:.0f} frames/s"
        )
        if stop:
            console.print(
                f"early stop: no better validation score for {cfg.patience} epochs (best: epoch {epoch + 1 - since_best})"
            )
            break

    ddp.barrier()  # DDP: the last checkpoint is written before any rank leaves
    if not ddp.main:  # DDP: the CLI's distributed.finish() holds this rank until rank 0 has evaluated
        return run_dir
    if cfg.eval_at_end and data.test:
        best_model = ck.model_from_checkpoint(ck.load_checkpoint(run_dir / ck.BEST), run_dir / ck.BEST).to(device)
        best_model.eval()
        evaluate_test(cfg, run_dir, best_model, data, console)
        report = f"test-split report in {run_dir / ck.EVAL_DIR} (quartiles.md, results.json, plots/)"
    else:
        report = "no test-split report (" + ("--no-eval" if not cfg.eval_at_end else "no test episodes") + ")"
    console.print(f"run in {run_dir} (config.json, metrics.jsonl, best.pt, last.pt); {report}")
    return run_dir


def evaluate_test(cfg: TrainConfig, run_dir: Path, model: ProgressModel, data: Data, console: Any) -> dict[str, Any]:
    """The test-split report of a finished run (baselines from its training split)."""
    from progress_model.evaluate import RunUnderTest, evaluate_loaded

    source = data.sources["test"]
    if data.mode == "frames":
        from progress_model.features import ComputedFeatures

        source = ComputedFeatures(model, data.test, cfg.cameras, source.precision, cfg.extract_batch, cfg.num_workers)
    elif data.mode == "features":
        source = data.sources["test"]
    run = RunUnderTest(run_dir.name, run_dir, model, source, data.precision)
    results = evaluate_loaded(
        [run],
        data.test,
        data.train,
        run_dir / ck.EVAL_DIR,
        audit=cfg.audit,
        plot_episodes=cfg.plot_episodes,
        seed=cfg.seed,
        extra={"runs": [str(run_dir)]},
    )
    console.print((run_dir / ck.EVAL_DIR / "quartiles.md").read_text())
    return results
