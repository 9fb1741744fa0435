"""Feature sources: where the head's SPP vectors come from during training and evaluation.

Every source answers `get(ep, frames) -> (T, V, F)` for episode `ep` (an index into its
refs) and absolute frame indices. A frozen backbone reads the on-disk cache; a finetuned
one recomputes; the shortcut audit swaps in noise or a frozen first frame.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader

from mcaptools.atomic import remove_stale_temps
from progress_model.cache import Extractor, FeatureCache, extract, extraction_mode
from progress_model.dataset import EpisodeRef, FrameDataset, identity_collate, loader_options
from progress_model.distributed import Dist
from progress_model.model import ProgressModel


class FeatureSource(Protocol):
    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor: ...


class CachedFeatures:
    """Rows of the frozen-backbone cache (float16), gathered from the memory maps."""

    def __init__(self, cache: FeatureCache, refs: Sequence[EpisodeRef], cameras: Sequence[str], ext: Extractor) -> None:
        self.maps = [[cache.read(r, c, ext) for c in cameras] for r in refs]

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.stack([m[frames] for m in self.maps[ep]], axis=1))


def _positions(known: np.ndarray, frames: np.ndarray) -> np.ndarray | None:
    """Where each of `frames` sits in the sorted `known`, or None when one of them is not there."""
    pos = np.searchsorted(known, frames)
    if len(frames) and (not len(known) or not np.array_equal(known[np.minimum(pos, len(known) - 1)], frames)):
        return None
    return pos


class ComputedFeatures:
    """Features computed now by the model's own backbone (finetuned models, or --no-cache)."""

    def __init__(
        self,
        model: ProgressModel,
        refs: Sequence[EpisodeRef],
        cameras: Sequence[str],
        precision: str = "fp32",
        batch_size: int = 32,
        num_workers: int = 0,
    ) -> None:
        self.model, self.refs, self.cameras = model, list(refs), tuple(cameras)
        self.precision, self.batch_size, self.num_workers = precision, batch_size, num_workers
        self._memo: tuple[int, np.ndarray, torch.Tensor] | None = None  # last episode's rows

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        frames = np.asarray(frames)
        if self._memo is not None and self._memo[0] == ep:
            pos = _positions(self._memo[1], frames)
            if pos is not None:
                return self._memo[2][torch.from_numpy(pos)]
        uniq = np.unique(frames)
        data = FrameDataset(self.refs, self.cameras, self.model.cfg.side, [(ep, int(k)) for k in uniq])
        loader = DataLoader(
            data,
            batch_size=self.batch_size,
            collate_fn=identity_collate,
            **loader_options(self.num_workers),
            generator=torch.Generator(),  # keep the global RNG untouched (resume must replay exactly)
        )
        with extraction_mode(self.model, self.precision):
            out = [
                extract(self.model, x.flatten(0, 1), self.precision).view(x.shape[0], x.shape[1], -1) for x in loader
            ]
        rows = torch.cat(out).cpu()
        self._memo = (ep, uniq, rows)
        return rows[torch.from_numpy(np.searchsorted(uniq, frames))]


class MappedFeatures:
    """Training and validation rows with the model's fixed input map applied once, not each step.

    `ProgressModel.input_map` (standardiser, then the --pca K projection) has no parameters and
    no randomness, so mapping every cached action frame once gives the steps exactly the vectors
    they would map themselves. Measured (the learns test, 2-core CPU, one thread): mapping 17 920-wide
    fp16 rows in each step was 101 of the 113 s its 8 epochs took. The rows (float32, V × K per
    frame: 1.5 KB for 3 views at K = 128, 1/70 of the cache's row) live in an unnamed temporary
    file under `folder` (the run directory; the system's temp folder where that is not on this
    node), memory-mapped: RAM stays bounded whatever the data size, and nothing is left behind,
    even by a killed run. Only with --pca: without it the mapped row is wider than the cached one.
    """

    mapped = True  # predict_video and the training steps skip the input map for these rows

    def __init__(
        self, model: ProgressModel, source: FeatureSource, refs: Sequence[EpisodeRef], folder: Path, chunk: int = 256
    ) -> None:
        self.starts = [r.start for r in refs]
        self.lengths = [r.length for r in refs]
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        shape = (max(int(self.offsets[-1]), 1), len(model.cfg.cameras), model.feat_proj.shape[-1])
        self._file = tempfile.TemporaryFile(dir=folder if folder.is_dir() else None)  # DDP: another node's run dir
        self._file.truncate(int(np.prod(shape)) * 4)
        self.rows = np.memmap(self._file, dtype=np.float32, mode="r+", shape=shape)
        device = model.feat_shift.device
        with torch.no_grad():
            for ep, r in enumerate(refs):
                for c in range(0, r.length, chunk):
                    frames = np.arange(r.start + c, r.start + min(c + chunk, r.length))
                    out = model.input_map(source.get(ep, frames).to(device)).cpu().numpy()
                    self.rows[self.offsets[ep] + c : self.offsets[ep] + c + len(frames)] = out

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        pos = np.asarray(frames) - self.starts[ep]
        if len(pos) and (pos.min() < 0 or pos.max() >= self.lengths[ep]):
            raise KeyError(f"episode {ep}: frames outside its action")
        return torch.from_numpy(self.rows[self.offsets[ep] + pos])


def rows_mapped(source: object) -> bool:
    """Whether `source`'s rows already went through the model's input map (MappedFeatures)."""
    return bool(getattr(source, "mapped", False))


class FrozenFirstFeatures:
    """Shortcut control: every frame of the fed video replaced by its first frame."""

    def __init__(self, source: FeatureSource) -> None:
        self.source = source

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        first = self.source.get(ep, np.asarray(frames[:1]))
        return first.expand(len(frames), *first.shape[1:])


class NoiseFeatures:
    """Shortcut control: frames replaced by uniform noise images.

    Features of a bank of `bank_size` noise images per camera are computed once; each
    frame draws one at random (seeded per episode), which has the distribution of
    fresh noise per frame at a fraction of the backbone cost.
    """

    def __init__(
        self,
        model: ProgressModel,
        n_views: int,
        precision: str = "fp32",
        bank_size: int = 256,
        seed: int = 0,
    ) -> None:
        g = torch.Generator().manual_seed(seed)
        s = model.cfg.side
        noise = torch.randint(0, 256, (bank_size * n_views, 3, s, s), generator=g, dtype=torch.uint8)
        with extraction_mode(model, precision):
            feats = extract(model, noise, precision)
        self.bank = feats.view(bank_size, n_views, -1).cpu()
        self.seed = seed

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        rng = np.random.default_rng([self.seed, ep, len(frames), int(frames[0]) if len(frames) else 0])
        return self.bank[torch.from_numpy(rng.integers(0, len(self.bank), size=len(frames)))]


def fill_cache(
    model: ProgressModel,
    refs: Sequence[EpisodeRef],
    cameras: Sequence[str],
    cache_dir: str | Path | None,
    precision: str,
    frames: Sequence[np.ndarray] | None = None,
    batch_size: int = 32,
    num_workers: int = 0,
    on_batch: Callable[[int, int], None] | None = None,
    ddp: Dist | None = None,
) -> int:
    """Fill the cache for `frames` (default: each action [t_S, t_E]); returns the rows computed.

    Under torchrun every rank fills its own share of the (episode, camera) entries, then waits for
    the others: the cache folder must be one every rank sees (a shared filesystem across machines).
    """
    cache = FeatureCache(cache_dir)
    ext = Extractor.of(model, precision)
    wanted = list(frames) if frames is not None else [r.frames for r in refs]
    if ddp is None or not ddp.active:
        return cache.fill(model, refs, cameras, wanted, ext, batch_size, num_workers, on_batch)
    ddp.on_main(lambda: remove_stale_temps(cache.dir))  # dead runs' temps, before any rank writes
    cache.clean_temps = False
    n = cache.fill(model, refs, cameras, wanted, ext, batch_size, num_workers, on_batch, shard=(ddp.rank, ddp.world))
    ddp.barrier()
    return n


def filled_cache_source(
    model: ProgressModel,
    refs: Sequence[EpisodeRef],
    cameras: Sequence[str],
    cache_dir: str | Path | None,
    precision: str,
    frames: Sequence[np.ndarray] | None = None,
    batch_size: int = 32,
    num_workers: int = 0,
    on_batch: Callable[[int, int], None] | None = None,
) -> CachedFeatures:
    """`fill_cache`, then a source reading from it."""
    fill_cache(model, refs, cameras, cache_dir, precision, frames, batch_size, num_workers, on_batch)
    return CachedFeatures(FeatureCache(cache_dir), refs, cameras, Extractor.of(model, precision))


def frame_picks(
    refs: Sequence[EpisodeRef], per_episode: int | None = None, total: int | None = None
) -> list[np.ndarray]:
    """Each episode's action frames, or at most `per_episode` (and `total` over all episodes)
    evenly spaced ones of them."""
    most = per_episode
    if total is not None:
        share = max(1, total // max(1, len(refs)))
        most = share if most is None else min(most, share)
    out = []
    for ref in refs:
        frames = ref.frames
        if most is not None and len(frames) > most:
            frames = frames[np.linspace(0, len(frames) - 1, most).round().astype(int)]
        out.append(frames)
    return out


class PickedFeatures:
    """The features of fixed frames of each episode, computed once and kept in memory (fp16, as
    cached): `feature_stats` and `feature_pca` (one pass per view) read them without
    recomputing the backbone when the training features are not cached."""

    def __init__(self, source: FeatureSource, picks: Sequence[np.ndarray]) -> None:
        self.picks = [np.asarray(f) for f in picks]
        self.rows = [source.get(ep, f).half() for ep, f in enumerate(self.picks)]

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        pos = _positions(self.picks[ep], np.asarray(frames))
        if pos is None:
            raise KeyError(f"episode {ep}: frames outside the picked ones")
        return self.rows[ep][torch.from_numpy(pos)].float()


def feature_stats(source: FeatureSource, picks: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view mean and std (V, F) of the SPP vectors of the picked frames of each episode."""
    total, total_sq, n = None, None, 0
    for ep, frames in enumerate(picks):
        x = source.get(ep, frames).double()  # (T, V, F)
        total = x.sum(0) if total is None else total + x.sum(0)
        total_sq = (x * x).sum(0) if total_sq is None else total_sq + (x * x).sum(0)
        n += len(frames)
    if total is None or total_sq is None:
        raise ValueError("no frames to compute feature statistics from")
    mean = total / n
    std = (total_sq / n - mean * mean).clamp_min(0.0).sqrt()
    return mean.float(), std.float()


def feature_pca(
    source: FeatureSource, picks: Sequence[np.ndarray], shift: torch.Tensor, scale: torch.Tensor, k: int
) -> torch.Tensor:
    """Per view, the top `k` principal directions of the standardised SPP vectors of the picked
    frames (`frame_picks(…, total=PCA_FRAMES)`), whitened: (V, F, k), so that those frames'
    coordinates are uncorrelated with unit variance. Directions the frames do not span (fewer
    frames than k) are zero. From the n × n Gram matrix, one view at a time: memory and time stay
    bounded (n ≤ PCA_FRAMES) whatever F is. Each direction's sign is fixed (its largest entry
    over the frames positive), so the map does not depend on the eigensolver's convention."""
    shift, scale = shift.float().cpu(), scale.float().cpu()
    out = []
    for v in range(len(shift)):
        z = torch.cat([(source.get(ep, f)[:, v].float() - shift[v]) * scale[v] for ep, f in enumerate(picks)])
        z -= z.mean(0)
        # float32 product: 4.5 s against float64's 9.0 s for n = 4005, F = 17 920 (2-core VM), entries
        # within 2.5e-7 of float64's (relative to the largest), the top 128 directions within 1e-7
        gram = (z @ z.T).double()
        lam, u = top_eigenpairs(gram, k)
        r = int(spanned(lam).sum())  # descending: the kept ones lead
        u = u * torch.where(u.gather(0, u.abs().argmax(0, keepdim=True)) < 0, -1.0, 1.0)
        w = torch.zeros(z.shape[1], k)
        w[:, :r] = z.T @ (u[:, :r] * (len(z) ** 0.5 / lam[:r])).float()
        out.append(w)  # z @ w = u·√n: unit variance per kept coordinate
    return torch.stack(out)


PCA_SUBSPACE_RESIDUAL = 1e-3  # above it (relative, any of the top k), the full eigh decides


def spanned(lam: torch.Tensor) -> torch.Tensor:
    """Which of descending eigenvalues the frames span (the directions feature_pca keeps)."""
    return lam > 1e-9 * lam[0].clamp_min(1e-30)


def top_eigenpairs(gram: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The `k` largest eigenvalues (descending) and their eigenvectors (n, k) of a symmetric PSD
    float64 matrix: `subspace_eigenpairs` where it converges, else the full eigh."""
    found = subspace_eigenpairs(gram, k)
    if found is not None:
        return found
    evals, evecs = torch.linalg.eigh(gram)  # ascending
    return evals.flip(0)[:k], evecs.flip(1)[:, :k]


def subspace_eigenpairs(gram: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """`top_eigenpairs` by torch.svd_lowrank (randomized subspace iteration: 2k columns, 6 passes,
    a fixed seed), or None when n < 8k (the full eigh is cheap there) or when a pair's residual
    ‖Gu − λu‖/λ exceeds PCA_SUBSPACE_RESIDUAL (a spectrum too flat to converge in 6 passes).
    Measured on n = 4005 training frames (2-core VM): 2.4 s against the full eigh's 12.4 s, the
    top-128 span equal to eigh's (smallest principal cosine 1 − 1e-8), residuals ≤ 1.6e-6."""
    n, q = gram.shape[0], 2 * k
    if n < 4 * q:
        return None
    with torch.random.fork_rng(devices=[]):  # its own fixed stream; the caller's is untouched
        torch.manual_seed(0)
        u, lam, _ = torch.svd_lowrank(gram, q=q, niter=6)
    u, lam = u[:, :k], lam[:k]
    residual = (gram @ u - u * lam).norm(dim=0) / lam.clamp_min(1e-30)
    return (lam, u) if bool((residual[spanned(lam)] <= PCA_SUBSPACE_RESIDUAL).all()) else None


@torch.no_grad()
def predict_video(model: ProgressModel, source: FeatureSource, ep: int, frames: np.ndarray) -> np.ndarray:
    """Progress for one fed video (fresh LSTM state), from its features."""
    device = model.out.weight.device
    feats = source.get(ep, np.asarray(frames)).to(device)
    y, _ = model.head(feats[None], mapped=rows_mapped(source))
    return y[0].float().cpu().numpy()
