"""Training: L1 on per-frame progress (+ the per-frame readout loss), Adam at `TrainConfig.lr` (default 1e-3, cosine).

    run_dir/
      config.json     TrainConfig + ModelConfig (every knob)
      split.json      train / val / test episode paths
      metrics.jsonl   one line per epoch
      last.pt         model + optimizer + RNG states + epoch (for --resume)
      best.pt         model of the epoch with the best validation score
      eval/           test-split tables, plots, results.json (end of training)

A frozen backbone (default) trains from the feature cache: features are computed
once per frame (cache.py) and each epoch trains only the head; with --pca the head's fixed input
map (standardiser and projection) is applied once per frame too (`map_inputs`). `--finetune`, or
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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from mcaptools.atomic import remove_stale_temps
from progress_model import runs as ck
from progress_model.config import TrainConfig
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
    with_copies,
)
from progress_model.distributed import Dist
from progress_model.distributed import start as start_distributed
from progress_model.errors import ModelError
from progress_model.model import ProgressModel, build_model
from progress_model.runs import extraction_precision, resolve_device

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

    train: list[EpisodeRef]  # the recorded training episodes, then their --frame-augment copies
    val: list[EpisodeRef]
    test: list[EpisodeRef]
    mode: str  # "features" (cached SPP vectors) | "frames" (decode + backbone each step)
    sources: dict[str, Any]  # split → FeatureSource
    precision: str
    copies: int = 0  # --frame-augment: train[i + k·n] is copy k of the recorded train[i]

    @property
    def recorded(self) -> list[EpisodeRef]:
        """The training episodes as recorded (what the split lists; without their copies)."""
        return self.train[: len(self.train) // (self.copies + 1)]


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
    cameras = cfg.model.cameras
    parts = {name: select(refs, split[name]) for name in ("train", "val", "test")}
    parts["train"] = with_copies(parts["train"], cfg.frame_augment)
    precision = resolve_precision(cfg.precision, device)
    if not cfg.model.finetune and cfg.cache:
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
                cameras,
                cfg.cache_dir,
                precision,
                batch_size=cfg.extract_batch,
                num_workers=cfg.num_workers,
                on_batch=lambda done, total: bar.update(task, completed=done, total=total),
                ddp=ddp,
            )
        sources: dict[str, Any] = {
            name: filled_cache_source(model, rs, cameras, cfg.cache_dir, precision) for name, rs in parts.items()
        }
        mode = "features"
    else:
        eval_precision = extraction_precision(cfg, device)  # a fine-tuned backbone's: as it trains
        sources = {
            name: ComputedFeatures(model, rs, cameras, eval_precision, cfg.extract_batch, cfg.num_workers)
            for name, rs in parts.items()
        }
        mode = "frames"
    return Data(parts["train"], parts["val"], parts["test"], mode, sources, precision, cfg.frame_augment)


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
    from progress_model.features import rows_mapped

    progress, mask = pad_labels([refs[e].labels(idx) for e, idx in batch])
    feats = torch.cat([source.get(e, idx) for e, idx in batch])
    lengths = [len(idx) for _, idx in batch]
    return {"feats": feats, "lengths": lengths, "progress": progress, "mask": mask, "mapped": rows_mapped(source)}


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
    mapped: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Σ absolute error, frames) of a packed batch: the LSTM's masked L1 plus `frame_loss` × the
    per-frame readout's (`ProgressModel.frame_out`); the loss is their ratio."""
    progress, mask = progress.to(device), mask.to(device)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda" if bf16 is None else bf16):
        pred, per_frame = model.packed_outputs(feats.to(device), lengths, mapped)
    m = mask.float()  # not pred's dtype: a bf16 sum of the mask rounds the frame count
    err = (torch.abs(pred.float() - progress) * m).sum()
    if frame_loss:
        # mask is a prefix per row, so its row-major selection is the packed frame order
        err = err + frame_loss * torch.abs(per_frame.float() - progress[mask.bool()]).sum()
    return err, m.sum()


@dataclass(frozen=True)
class InputAugment:
    """Noise on a packed batch of mapped inputs (ΣT, V, K) of sequences `lengths` long, in
    `ProgressModel.input_map`'s units (1 = one training sd): per-frame noise, a per-sequence
    offset, and whole views blanked per sequence (TrainConfig.feature_noise / feature_shift /
    view_dropout). Drawn from torch's global stream, as dropout is, so a seeded run repeats."""

    noise: float = 0.0
    shift: float = 0.0
    view_dropout: float = 0.0

    @classmethod
    def of(cls, cfg: TrainConfig) -> InputAugment:
        return cls(cfg.feature_noise, cfg.feature_shift, cfg.view_dropout)

    @property
    def active(self) -> bool:
        return bool(self.noise or self.shift or self.view_dropout)

    def __call__(self, x: torch.Tensor, lengths: list[int]) -> torch.Tensor:
        x = x.float()
        b, (_, v, k) = len(lengths), x.shape
        reps = torch.tensor(lengths, device=x.device)
        if self.noise:
            x = x + self.noise * torch.randn_like(x)
        if self.shift:
            x = x + torch.repeat_interleave(self.shift * torch.randn(b, v, k, device=x.device), reps, dim=0)
        if self.view_dropout:
            keep = (torch.rand(b, v, 1, device=x.device) >= self.view_dropout).float()
            x = x * torch.repeat_interleave(keep, reps, dim=0)
        return x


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
    mapped: bool = False,
    augment: InputAugment | None = None,
) -> torch.Tensor:
    """One Adam step of the batch loss (`batch_error`); returns the loss (its finiteness is the caller's).

    Under DDP this rank holds a share of the global batch: the loss is the global one (Σ of every
    rank's error / Σ of their frames) and the gradients are summed over ranks, so the step equals
    one process's step on the whole batch.
    bf16: autocast the head (default: on CUDA). On CPUs with native bf16 (AMX) the FC 512s ran
    1.4–2× faster so while each step still mapped 17 920-wide rows (645 → 920–1030 frames/s of head
    training on the learning benchmark); since the map is applied once (`map_inputs`, session 12) an
    epoch there trains at ~27 000 frames/s.
    mapped: `feats` are `ProgressModel.input_map`'s output (features.MappedFeatures).
    augment: noise on the mapped inputs (`InputAugment`; training only).
    """
    err = frames = torch.zeros((), device=device)
    if lengths:  # DDP: a last global batch smaller than the world leaves some rank no sequence
        if augment is not None and augment.active:
            feats = feats.to(device)
            feats, mapped = augment(feats if mapped else model.input_map(feats), lengths), True
        err, frames = batch_error(model, feats, lengths, progress, mask, device, bf16, frame_loss, mapped)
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
    """Mean of whole-video and pooled-quartile MAE (%) on the validation split (`evaluate.validation_score`)."""
    from progress_model.evaluate import validation_score
    from progress_model.features import predict_video

    model.eval()
    return validation_score(lambda ep, fr: predict_video(model, source, ep, fr), refs)


# --- the run, step by step ---------------------------------------------------------------------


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
    from rich.console import Console

    with contextlib.ExitStack() as held:
        return _train(cfg, resume, overwrite, overrides, console or Console(stderr=True, soft_wrap=True), held)


@dataclass
class Job:
    """What every step of a run reads: its config, folder, place in the torchrun job and device."""

    cfg: TrainConfig
    dir: Path
    ddp: Dist
    device: torch.device
    console: Any
    resume: bool


@dataclass
class State:
    """What the steps advance: the model, its optimizer, the sampling stream and the counters."""

    model: ProgressModel
    opt: torch.optim.Adam
    np_rng: np.random.Generator
    epoch: int = 0  # epochs done
    step: int = 0
    best: float = math.inf  # best validation score so far
    since_best: int = 0  # epochs since it
    total_steps: int = 0  # of the whole run (the learning-rate schedule's length)


def _train(
    cfg: TrainConfig,
    resume: bool,
    overwrite: bool,
    overrides: dict[str, Any] | None,
    console: Any,
    held: contextlib.ExitStack,
) -> Path:
    ddp = start_distributed()  # DDP: under torchrun, join the job; else one rank, every ddp call a no-op
    run_dir = Path(cfg.run_dir)  # on resume: the folder named, whatever its config.json says
    cfg, stored, ckpt = open_run(cfg, run_dir, resume, overwrite, overrides, held, ddp)
    job = Job(cfg, run_dir, ddp, ddp.device(resolve_device(cfg.device)), console, resume)  # DDP: cuda:LOCAL_RANK
    seed_everything(cfg.seed, job.device)
    np_rng = np.random.default_rng(cfg.seed)
    refs = find_training_episodes(cfg.data, cfg.model.cameras)
    split = choose_split(job, refs)
    write_config(job, stored, split, refs)
    state = restore(job, ckpt, np_rng)
    data = build_data(cfg, state.model, split, refs, job.device, console, ddp)
    if ckpt is None:
        fit_input_maps(state.model, data)
    map_inputs(job, state.model, data)
    state.total_steps = cfg.epochs * steps_per_epoch(cfg, len(data.recorded))
    seed_streams(job, state, ckpt)
    for epoch in range(state.epoch, cfg.epochs):
        train_loss, n_frames, seconds = run_epoch(job, state, data, epoch)
        val = validate(job, state, data)
        record = score_epoch(job, state, epoch, train_loss, val, n_frames, seconds)
        checkpoint(job, state, record)
        if record["early_stop"]:
            break
    ddp.barrier()  # DDP: the last checkpoint is written before any rank leaves
    if ddp.main:  # DDP: the CLI's distributed.finish() holds the other ranks until rank 0 has evaluated
        final_report(job, data)
    return run_dir


def open_run(
    cfg: TrainConfig,
    run_dir: Path,
    resume: bool,
    overwrite: bool,
    overrides: dict[str, Any] | None,
    held: contextlib.ExitStack,
    ddp: Dist,
) -> tuple[TrainConfig, dict[str, Any], dict[str, Any] | None]:
    """(config, stored config.json, last.pt) of the run: a new run's folder prepared, or the
    resumed run's config with what may change (RESUMABLE) changed, checked against its last.pt.
    Everything is checked before anything is written; the folder is locked into `held`."""
    if not resume:
        if not cfg.data:
            raise ModelError(None, "no training data given (--data FOLDER)")
        cfg.validate()
        cfg.data = [os.path.abspath(p) for p in cfg.data]
        if cfg.cache_dir:
            cfg.cache_dir = os.path.abspath(cfg.cache_dir)
        ddp.on_main(lambda: prepare_run_dir(run_dir, overwrite, held))  # DDP: rank 0 writes; its error stops all
        return cfg, {}, None
    if not (run_dir / ck.CONFIG_FILE).is_file():
        raise ModelError(run_dir, "nothing to resume (no config.json)")
    ddp.on_main(lambda: held.enter_context(ck.lock_run_dir(run_dir)))  # DDP: rank 0 holds it for all
    stored = ck.read_json(run_dir / ck.CONFIG_FILE)
    cfg = TrainConfig.from_dict(stored["train"])
    for k, v in (overrides or {}).items():  # what may change on resume (config.RESUMABLE)
        setattr(cfg, k, v)
    cfg.validate()
    ckpt = ck.load_checkpoint(run_dir / ck.LAST)
    check_resumable(run_dir, stored, ckpt)
    ddp.on_main(lambda: remove_stale_temps(run_dir))
    return cfg, stored, ckpt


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


def choose_split(job: Job, refs: Sequence[EpisodeRef]) -> dict[str, Any]:
    """The run's split.json on resume (checked like a --split-file: it may have been edited, or
    episodes removed since), else the --split-file, else a seeded split."""
    cfg = job.cfg
    if job.resume:
        split = load_split(job.dir / ck.SPLIT_FILE, refs)
    elif cfg.split_file:
        split = load_split(cfg.split_file, refs)
    else:
        split = make_split(refs, cfg.seed, cfg.val_fraction, cfg.test_fraction)
    if not split["train"]:
        raise ModelError(job.dir, "the split has no training episodes")
    return split


def write_config(job: Job, stored: dict[str, Any], split: dict[str, Any], refs: Sequence[EpisodeRef]) -> None:
    """config.json (every knob and the provenance; on resume: what changed, this job) and a new
    run's split.json, by rank 0. A resume on a device that computes features in another
    precision than the run's is refused first."""
    from progress_model.cache import resolve_precision

    cfg, ddp = job.cfg, job.ddp
    precision = resolve_precision(cfg.precision, job.device)  # as build_data resolves it
    was = stored.get("provenance", {}).get("precision")  # None: a run from before provenance
    if job.resume and was is not None and was != precision:
        raise ModelError(
            job.dir,
            f"--device {cfg.device} computes features in {precision}, the run's were {was}: "
            f"resume on a device with {was} (or start a new run)",
        )
    digests = {r.path: r.image_digest for part in ("train", "val", "test") for r in select(refs, split[part])}
    config_json: dict[str, Any] = {
        "train": cfg.to_dict(),
        "model": cfg.model.to_dict(),
        "provenance": ck.provenance(job.device, precision, cfg.cache_dir, digests),
    }
    if ddp.active or "world_size" in stored:  # DDP: the (last) job's rank count
        config_json["world_size"] = ddp.world
    if ddp.main:
        ck.write_json(job.dir / ck.CONFIG_FILE, config_json)
    if not job.resume and ddp.main:
        ck.write_json(job.dir / ck.SPLIT_FILE, split)


def restore(job: Job, ckpt: dict[str, Any] | None, np_rng: np.random.Generator) -> State:
    """A new model and optimizer, or last.pt's with its counters (metrics.jsonl trimmed to them)."""
    cfg = job.cfg
    model = build_model(cfg.model) if ckpt is None else ck.model_from_checkpoint(ckpt, job.dir / ck.LAST)
    model.to(job.device)
    state = State(model, make_optimizer(model, cfg), np_rng)
    if ckpt is None:
        return state
    try:
        state.opt.load_state_dict(ckpt["optimizer"])
    except (KeyError, ValueError) as e:
        raise ModelError(job.dir / ck.LAST, f"optimizer state does not fit ({e})") from e
    for group in state.opt.param_groups:
        group["lr"] = cfg.lr
    state.epoch, state.step, state.best = int(ckpt["epoch"]), int(ckpt["step"]), float(ckpt["best_score"])
    state.since_best = int(ckpt.get("since_best", 0))
    if job.ddp.main:
        _trim_metrics(job.dir, state.epoch)
    return state


def fit_input_maps(model: ProgressModel, data: Data) -> None:
    """A new model's fixed input maps from the training frames: the standardiser's mean/std
    (--normalize) and the whitened principal directions (--pca)."""
    from progress_model.config import PCA_FRAMES
    from progress_model.features import FeatureSource, PickedFeatures, feature_pca, feature_stats, frame_picks

    if not (model.cfg.normalize or model.cfg.pca):
        return
    source: FeatureSource
    if data.mode == "features":  # cached: every frame for the statistics, capped for the projection
        source = data.sources["train"]
        stats_picks, pca_picks = frame_picks(data.train), frame_picks(data.train, total=PCA_FRAMES)
    else:  # recomputed features: an extraction per pass, so a few frames, computed once for both
        stats_picks = pca_picks = frame_picks(data.train, 32, PCA_FRAMES)
        source = PickedFeatures(data.sources["train"], pca_picks)
    if model.cfg.normalize:
        model.set_feature_stats(*feature_stats(source, stats_picks))
    if model.cfg.pca:
        dirs = model.feat_proj.shape[-1]
        model.set_feature_pca(feature_pca(source, pca_picks, model.feat_shift, model.feat_scale, dirs))


def map_inputs(job: Job, model: ProgressModel, data: Data) -> None:
    """With cached features and --pca: the training and validation rows through the model's fixed
    input map once (features.MappedFeatures), so the steps start at FC 512. Test-split evaluation
    keeps the cached rows, as `evaluate` reads them."""
    from progress_model.features import MappedFeatures

    if data.mode != "features" or not model.cfg.pca:
        return
    for name, refs in (("train", data.train), ("val", data.val)):
        if refs:
            data.sources[name] = MappedFeatures(model, data.sources[name], refs, job.dir)


def seed_streams(job: Job, state: State, ckpt: dict[str, Any] | None) -> None:
    """The random streams where last.pt left them (after cache filling, which draws no random
    numbers); under DDP each rank its own dropout stream (the sampling stream np_rng is shared)."""
    if ckpt is not None:
        set_rng_state(ckpt["rng"], state.np_rng)
    ddp = job.ddp
    if ddp.active:  # DDP
        ranks = ckpt["rng"].get("torch_ranks", []) if ckpt is not None else []
        if ddp.rank < len(ranks):
            torch.set_rng_state(ranks[ddp.rank])
        else:
            torch.manual_seed(job.cfg.seed * 1_000_003 + 7919 * ddp.rank + state.epoch)


Batch = list[tuple[int, np.ndarray]]  # (training episode, frame indices) per sequence


def draw_batches(job: Job, state: State, data: Data) -> list[Batch]:
    """An epoch's batches: samples-per-episode sequences per recorded training episode, shuffled,
    each from the recording or one of its --frame-augment copies at random, drawn from the sampling
    stream. DDP: every rank draws the same global batches and takes its share of each."""
    cfg, rng, train = job.cfg, state.np_rng, data.train
    order = rng.permutation(np.repeat(np.arange(len(data.recorded)), cfg.samples_per_episode))
    if data.copies:  # drawn only then: a run without copies keeps its stream as before
        order = order + len(data.recorded) * rng.integers(0, data.copies + 1, size=len(order))
    seqs = [(int(e), sample_indices(rng, train[e], cfg.sampling)) for e in order]
    batches = [seqs[i : i + cfg.batch_size] for i in range(0, len(seqs), cfg.batch_size)]
    if job.ddp.active:
        batches = [b[job.ddp.rank :: job.ddp.world] for b in batches]
    return batches


def epoch_inputs(job: Job, state: State, data: Data, batches: list[Batch]) -> Iterator[dict[str, Any]]:
    """Each batch's packed inputs {"feats", "lengths", "progress", "mask"}, in order: from the
    feature cache, or decoded by a DataLoader (set up now: its seed is drawn from the sampling
    stream) and run through the backbone."""
    frames: Iterator[dict[str, Any]] | None = None
    if data.mode == "frames":
        mine = [s for b in batches for s in b]
        ends = np.cumsum([len(b) for b in batches])
        frames = iter(
            DataLoader(
                SequenceDataset(data.train, job.cfg.model.cameras, state.model.cfg.side, mine),
                batch_sampler=[list(range(e - len(b), e)) for b, e in zip(batches, ends) if b],
                collate_fn=identity_collate,
                **loader_options(job.cfg.num_workers),
                generator=torch.Generator().manual_seed(int(state.np_rng.integers(2**62))),
            )
        )

    def inputs(batch: Batch) -> dict[str, Any]:
        if not batch:  # DDP: no share of a small last batch; the step still joins the all-reduce
            return {"feats": torch.zeros(0), "lengths": [], "progress": torch.zeros(0, 0), "mask": torch.zeros(0, 0)}
        if frames is None:
            return cached_batch(data.sources["train"], data.train, batch)
        b = next(frames)
        b["feats"] = frames_batch_features(state.model, b["frames"], data.precision, job.device)
        b["lengths"] = b["lengths"].tolist()
        return b

    return (inputs(batch) for batch in batches)


def run_epoch(job: Job, state: State, data: Data, epoch: int) -> tuple[float, int, float]:
    """One epoch of Adam steps: (mean training loss, frames trained on, seconds); the job's
    frames and its slowest rank's time under DDP. A non-finite loss or weight stops the run."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    cfg, ddp = job.cfg, job.ddp
    state.model.train()
    t0 = time.perf_counter()
    batches = draw_batches(job, state, data)
    augment = InputAugment.of(cfg)
    losses: list[float] = []
    n_frames = 0
    columns = (
        TextColumn("epoch {task.fields[epoch]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}"),  # "–" until the first step ends (not "nan")
        TextColumn("{task.fields[fps]:.0f} frames/s"),
        TimeElapsedColumn(),
    )
    with Progress(
        *columns, console=job.console, transient=True, disable=not job.console.is_terminal or not ddp.main
    ) as bar:
        task = bar.add_task("train", total=len(batches), epoch=f"{epoch + 1}/{cfg.epochs}", loss="–", fps=0.0)
        for b in epoch_inputs(job, state, data, batches):
            for group in state.opt.param_groups:
                group["lr"] = lr_at(cfg, state.step, state.total_steps)
            loss = train_step(
                state.model,
                state.opt,
                b["feats"],
                b["lengths"],
                b["progress"],
                b["mask"],
                job.device,
                data.precision == "bf16",
                ddp,
                cfg.frame_loss,
                b.get("mapped", False),
                augment,
            )
            if not torch.isfinite(loss):
                raise nan_stop(job, epoch, f"loss became {loss.item()} at step {state.step + 1}")
            state.step += 1
            losses.append(loss.item())
            n_frames += int(b["mask"].sum())
            bar.update(task, advance=1, loss=f"{np.mean(losses):.4f}", fps=n_frames / (time.perf_counter() - t0))
    seconds = time.perf_counter() - t0
    if ddp.active:  # DDP: the job's frames and its slowest rank's time
        n_frames = int(ddp.sum(torch.tensor(n_frames)))
        seconds = max(ddp.gather(seconds))
    if not _all_finite(state.model):
        raise nan_stop(job, epoch, "weights became non-finite")
    return (float(np.mean(losses)) if losses else float("nan")), n_frames, seconds


def validate(job: Job, state: State, data: Data) -> dict[str, float] | None:
    """The validation score (`val_score`; None without validation episodes). DDP: rank 0
    validates and every rank gets its result, so all take the same early-stop decision."""
    ddp = job.ddp
    val = ddp.on_main(lambda: val_score(state.model, data.val, data.sources["val"]) if data.val else None)
    return ddp.broadcast(val)


def score_epoch(
    job: Job,
    state: State,
    epoch: int,
    train_loss: float,
    val: dict[str, float] | None,
    n_frames: int,
    seconds: float,
) -> dict[str, Any]:
    """The epoch's metrics line; the best score and the early-stop count move on. The score is the
    validation score, or 100 × the training loss without validation episodes."""
    score = val["score"] if val else train_loss * 100
    if not math.isfinite(score):
        raise nan_stop(job, epoch, "validation score became NaN")
    is_best = score < state.best
    state.since_best = 0 if is_best else state.since_best + 1
    if is_best:
        state.best = score
    return {
        "epoch": epoch + 1,
        "step": state.step,
        "train_loss": train_loss,
        "val": val,
        "score": score,
        "best": is_best,
        "frames_per_s": n_frames / max(seconds, 1e-9),
        "seconds": round(seconds, 3),
        "lr": lr_at(job.cfg, state.step - 1, state.total_steps),
        "early_stop": bool(val) and job.cfg.patience > 0 and state.since_best >= job.cfg.patience,
    }


def checkpoint(job: Job, state: State, record: dict[str, Any]) -> None:
    """Rank 0 writes the epoch: metrics, best.pt, then last.pt (a kill anywhere in between replays
    this epoch on resume), and prints it."""
    ddp, epochs = job.ddp, record["epoch"]
    torch_ranks = ddp.gather(torch.get_rng_state()) if ddp.active else None  # DDP: every rank's dropout stream
    if not ddp.main:  # DDP: only rank 0 writes and prints
        return
    _append_metrics(job.dir, record)
    if record["best"]:
        save(job, state, ck.BEST, epochs, with_state=False)
    save(job, state, ck.LAST, epochs, with_state=True, torch_ranks=torch_ranks)
    val = record["val"]
    val_txt = f" val MAE whole {val['whole']:.2f}% quartiles {val['quartiles']:.2f}%" if val else ""
    job.console.print(
        f"epoch {epochs}/{job.cfg.epochs} loss {record['train_loss']:.4f}{val_txt}"
        f"{' (best)' if record['best'] else ''} {record['frames_per_s']:.0f} frames/s"
    )
    if record["early_stop"]:
        job.console.print(
            f"early stop: no better validation score for {job.cfg.patience} epochs (best: epoch {epochs - state.since_best})"
        )


def save(
    job: Job, state: State, name: str, epoch: int, with_state: bool, torch_ranks: list[torch.Tensor] | None = None
) -> None:
    """A checkpoint: the model and counters; with_state (last.pt): the optimizer and random streams too."""
    payload: dict[str, Any] = {
        "model_config": job.cfg.model.to_dict(),
        "train_config": job.cfg.to_dict(),
        "model": state.model.state_dict(),
        "epoch": epoch,
        "step": state.step,
        "best_score": state.best,
        "since_best": state.since_best,
    }
    if with_state:
        payload["optimizer"] = state.opt.state_dict()
        payload["rng"] = rng_state(state.np_rng)
        if job.ddp.active:
            payload["rng"]["torch_ranks"] = torch_ranks
    ck.save_checkpoint(job.dir / name, payload)


def nan_stop(job: Job, epoch: int, what: str) -> ModelError:
    """The error that stops a run gone non-finite, naming the last good checkpoint."""
    last = job.dir / ck.LAST
    kept = (
        f"kept last good checkpoint {last} (epoch {int(ck.load_checkpoint(last)['epoch'])})"
        if last.is_file()
        else "no checkpoint had been written yet"
    )
    return ModelError(job.dir, f"{what} in epoch {epoch + 1} (lr {job.cfg.lr:g}): training stopped; {kept}")


def final_report(job: Job, data: Data) -> None:
    """The test-split report of best.pt (unless --no-eval or no test episodes), then where the run is."""
    cfg, run_dir = job.cfg, job.dir
    if cfg.eval_at_end and data.test:
        best_model = ck.model_from_checkpoint(ck.load_checkpoint(run_dir / ck.BEST), run_dir / ck.BEST).to(job.device)
        best_model.eval()
        evaluate_test(cfg, run_dir, best_model, data, job.console)
        report = f"test-split report in {run_dir / ck.EVAL_DIR} (quartiles.md, results.json, plots/)"
    else:
        report = "no test-split report (" + ("--no-eval" if not cfg.eval_at_end else "no test episodes") + ")"
    job.console.print(f"run in {run_dir} (config.json, metrics.jsonl, best.pt, last.pt); {report}")


def evaluate_test(cfg: TrainConfig, run_dir: Path, model: ProgressModel, data: Data, console: Any) -> dict[str, Any]:
    """The test-split report of a finished run (baselines from its training split)."""
    from progress_model.evaluate import RunUnderTest, evaluate_loaded

    source = data.sources["test"]
    if data.mode == "frames":  # the best model's backbone, not the last one's
        from progress_model.features import ComputedFeatures

        source = ComputedFeatures(
            model, data.test, cfg.model.cameras, source.precision, cfg.extract_batch, cfg.num_workers
        )
    run = RunUnderTest(run_dir.name, run_dir, model, source, data.precision)
    results = evaluate_loaded(
        [run],
        data.test,
        data.recorded,
        run_dir / ck.EVAL_DIR,
        audit=cfg.audit,
        plot_episodes=cfg.plot_episodes,
        seed=cfg.seed,
        extra={"runs": [str(run_dir)]},
    )
    console.print((run_dir / ck.EVAL_DIR / "quartiles.md").read_text())
    return results
