"""Frozen-backbone feature cache: each frame's SPP vector computed once, kept on disk as fp16.

One entry per (episode images, camera, extractor), keyed by sha256 of the episode's
`image_digest`, the camera, the backbone name, the sha256 of the backbone weights,
the input size, the SPP levels and the extraction precision (and a --frame-augment copy's
number). An entry is three files
under `<cache_dir>/v1/`:

    <key>.npy        (frame_count, F) float16, memory-mapped; rows filled as computed
    <key>.mask.npy   (frame_count,) uint8, 1 where the row is computed (set after the row is flushed)
    <key>.json       what the entry is (episode path, camera, backbone, …), for `cache_report`

Only the frames asked for are computed (training asks for [t_S, t_E]); a killed
extraction keeps every flushed batch and resumes from the mask.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mcaptools.atomic import TMP_PREFIX, atomic_write, remove_stale_temps
from progress_model.augment import AUGMENT_VERSION
from progress_model.dataset import (
    DECODE_VERSION,
    EpisodeRef,
    FrameDataset,
    frame_buffer,
    identity_collate,
    loader_options,
)
from progress_model.errors import ModelError
from progress_model.model import ProgressModel, state_digest

LAYOUT = "v1"
CUDA_EXTRACT_BATCH = 256  # frames per backbone batch on a GPU, at least (small batches leave it idle)


def default_cache_dir() -> Path:
    """$MCAPPROG_CACHE_DIR, else the user's cache dir (platformdirs: ~/.cache/mcapprog/features on Linux)."""
    env = os.environ.get("MCAPPROG_CACHE_DIR")
    if env:
        return Path(env)
    from platformdirs import user_cache_path

    return user_cache_path("mcapprog") / "features"


# --- precision --------------------------------------------------------------------------------


def bf16_supported(device: torch.device) -> bool:
    """bf16 autocast is worth it on CUDA and on CPUs with native bf16 (oneDNN reports it)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    if precision == "auto":
        return "bf16" if bf16_supported(device) else "fp32"
    if precision not in ("bf16", "fp32"):
        raise ModelError(None, f"unknown precision {precision!r} (auto, bf16 or fp32)")
    return precision


@torch.no_grad()
def extract(model: ProgressModel, frames: torch.Tensor, precision: str, chunk: int = 64) -> torch.Tensor:
    """SPP vectors (N, F) float32 of frames (N, 3, H, W); bf16 autocast + channels_last when asked.

    Runs `chunk` frames at a time: a whole training batch at once would need GBs of activations.
    """
    device = next(model.parameters()).device
    out = []
    for part in frames.split(chunk):
        part = part.to(device, non_blocking=True)
        if precision == "bf16":
            part = part.contiguous(memory_format=torch.channels_last)
            with torch.autocast(device.type, dtype=torch.bfloat16):
                out.append(model.features(part).float())
        else:
            out.append(model.features(part).float())
    return torch.cat(out) if out else torch.zeros(0, model.cfg.feature_dim, device=device)


def set_channels_last(module: torch.nn.Module, on: bool) -> None:
    """Conv weights in channels-last memory (what oneDNN's bf16 kernels want), or back."""
    fmt = torch.channels_last if on else torch.contiguous_format
    module.to(memory_format=fmt)  # type: ignore[call-overload]  # valid at run time, absent from the stubs


@contextlib.contextmanager
def extraction_mode(model: ProgressModel, precision: str) -> Iterator[None]:
    """Eval mode (and channels-last weights for bf16) for a while; the previous state after."""
    was_training = model.training
    model.eval()
    set_channels_last(model.backbone, precision == "bf16")
    try:
        yield
    finally:
        set_channels_last(model.backbone, False)
        model.train(was_training)


# --- entries ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Extractor:
    """Everything that determines a frame's features besides the image itself."""

    backbone: str
    weights_sha256: str
    input_size: int
    spp_levels: tuple[int, ...]
    precision: str
    dim: int

    @classmethod
    def of(cls, model: ProgressModel, precision: str) -> Extractor:
        cfg = model.cfg
        return cls(
            cfg.backbone,
            state_digest(model.backbone),
            cfg.side,
            tuple(cfg.spp_levels),
            precision,
            cfg.feature_dim,
        )

    def key(self, image_digest: str, camera: str, color_order: str = "RGB", look: int = 0) -> str:
        parts = [f"look{look}.v{AUGMENT_VERSION}"] if look else []  # an augmented copy (--frame-augment)
        text = "|".join(
            [
                image_digest,
                camera,
                color_order.upper(),  # the same JPEG bytes decode to other arrays in another order
                DECODE_VERSION,
                self.backbone,
                self.weights_sha256,
                str(self.input_size),
                ",".join(map(str, self.spp_levels)),
                self.precision,
                *parts,
            ]
        )
        return hashlib.sha256(text.encode()).hexdigest()[:40]


# path → ((size, mtime_ns, ctime_ns, inode), digest): each episode's frames are read once per process
_DIGESTS: dict[str, tuple[tuple[int, int, int, int], str]] = {}


def frames_digest(path: str) -> str:
    """The digest of an episode's JPEG bytes as read now (EpisodeReader.frames_digest), memoised
    per process while the file's size, mtime, ctime and inode stay. Costs one read of every frame per
    episode and process: 20-40 ms for an 18 MB sample episode (~1 GB/s from the page cache),
    ~0.25 s for a real 1200-frame Mobile ALOHA one (216 MB); its features take minutes."""
    from mcaptools.episode.reader import EpisodeReader

    st = os.stat(path)
    sig = (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    known = _DIGESTS.get(path)
    if known is None or known[0] != sig:
        with EpisodeReader(path) as reader:
            known = _DIGESTS[path] = (sig, reader.frames_digest())
    return known[1]


class FeatureCache:
    """Entries under `root/v1/`; see the module docstring."""

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()
        self.dir = self.root / LAYOUT
        # False while ranks of a torchrun job (maybe on other machines: their pids mean nothing
        # here) fill the folder together; rank 0 removes dead runs' temps before they start
        self.clean_temps = True

    def key(self, ref: EpisodeRef, camera: str, ext: Extractor) -> str:
        """An entry's key, from the digest of the JPEG bytes the episode holds now (frames_digest),
        not the `image_digest` its metadata claims: frames edited after convert get new entries."""
        return ext.key(frames_digest(ref.path), camera, ref.color_order, ref.look)

    def _paths(self, key: str) -> tuple[Path, Path, Path]:
        return self.dir / f"{key}.npy", self.dir / f"{key}.mask.npy", self.dir / f"{key}.json"

    def _create(self, key: str, rows: int, dim: int, meta: dict[str, Any]) -> None:
        """Make an entry's files; each appears by rename, the .json last (it marks the entry valid)."""
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # --cache-dir names a file, or a folder below one, or one we may not write
            raise ModelError(self.root, f"cannot make the feature cache folder here ({e.strerror or e})") from e
        if self.clean_temps:
            remove_stale_temps(self.dir)
        feats, mask, info = self._paths(key)
        for path, shape, dtype in ((feats, (rows, dim), np.float16), (mask, (rows,), np.uint8)):
            tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")
            arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)  # sparse file
            arr.flush()
            del arr
            os.replace(tmp, path)
        with atomic_write(info) as f:
            f.write(json.dumps(meta, indent=1).encode())

    def entry(self, ref: EpisodeRef, camera: str, ext: Extractor) -> tuple[np.memmap, np.memmap]:
        """(features, mask) memmaps of one entry, opened read-write; created if absent."""
        key = self.key(ref, camera, ext)
        feats, mask, info = self._paths(key)
        if not info.is_file():
            meta = {"episode": ref.path, "camera": camera, "frame_count": ref.frame_count, **asdict(ext)}
            if ref.look:
                meta["look"] = ref.look
            self._create(key, ref.frame_count, ext.dim, meta)
        try:
            f = np.load(feats, mmap_mode="r+")
            m = np.load(mask, mmap_mode="r+")
        except (OSError, ValueError) as e:
            raise ModelError(feats, f"corrupt cache entry ({e}); clear the cache") from e
        if f.shape != (ref.frame_count, ext.dim) or m.shape != (ref.frame_count,):
            raise ModelError(feats, f"cache entry has shape {f.shape}, expected {(ref.frame_count, ext.dim)}")
        return f, m

    def read(self, ref: EpisodeRef, camera: str, ext: Extractor) -> np.memmap:
        """Read-only features (frame_count, F) float16 of a filled entry."""
        feats, _, _ = self._paths(self.key(ref, camera, ext))
        return np.load(feats, mmap_mode="r")

    def missing(self, ref: EpisodeRef, camera: str, ext: Extractor, frames: np.ndarray) -> np.ndarray:
        _, mask = self.entry(ref, camera, ext)
        return frames[mask[frames] == 0]

    def fill(
        self,
        model: ProgressModel,
        refs: Sequence[EpisodeRef],
        cameras: Sequence[str],
        frames: Sequence[np.ndarray],  # per ref: absolute frame indices wanted
        ext: Extractor,
        batch_size: int = 32,
        num_workers: int = 0,
        on_batch: Callable[[int, int], None] | None = None,  # (frames done, frames total)
        shard: tuple[int, int] = (0, 1),  # (rank, world): this rank's share of the entries only
    ) -> int:
        """Compute the missing features; returns how many (frame, camera) rows were computed.

        With `shard` (rank, N), N > 1: a deterministic, frame-balanced 1/N of the (episode, camera)
        entries, disjoint between ranks (an entry shared by two refs goes to one rank).
        """
        from torch.utils.data import DataLoader

        from progress_model.distributed import shard_of

        pairs = [(i, cam) for i in range(len(refs)) for cam in cameras]
        if shard[1] > 1:
            by_key = {self.key(refs[i], cam, ext): (i, cam) for i, cam in reversed(pairs)}
            pairs = sorted(by_key.values())
            pairs = shard_of(pairs, [len(frames[i]) for i, _ in pairs], *shard)
        todo: list[tuple[int, str, int]] = []
        for i, cam in pairs:
            todo += [(i, cam, int(k)) for k in self.missing(refs[i], cam, ext, np.asarray(frames[i]))]
        if not todo:
            return 0
        # on a GPU: big batches, decoded by the workers into pinned memory, copied without waiting
        on_gpu = next(model.parameters()).device.type == "cuda"
        data = _CameraFrames(refs, model.cfg.side, todo)
        loader = DataLoader(
            data,
            batch_size=max(batch_size, CUDA_EXTRACT_BATCH) if on_gpu else batch_size,
            collate_fn=identity_collate,
            pin_memory=on_gpu,
            **loader_options(num_workers),
            generator=torch.Generator(),  # leave the global RNG alone: training must not depend on cache state
        )
        open_entries: dict[tuple[int, str], tuple[np.memmap, np.memmap]] = {}
        done = 0
        with extraction_mode(model, ext.precision):
            for frames_t, items in loader:
                chunk = len(frames_t) if on_gpu else 64
                out = extract(model, frames_t, ext.precision, chunk).cpu().numpy().astype(np.float16)
                touched: dict[tuple[int, str], list[tuple[int, int]]] = {}
                for row, (i, cam, k) in enumerate(items):
                    touched.setdefault((i, cam), []).append((row, k))
                for (i, cam), rows in touched.items():
                    if (i, cam) not in open_entries:
                        open_entries[(i, cam)] = self.entry(refs[i], cam, ext)
                    f, m = open_entries[(i, cam)]
                    r_idx = np.array([r for r, _ in rows])
                    k_idx = np.array([k for _, k in rows])
                    f[k_idx] = out[r_idx]
                    f.flush()  # rows reach the file before the mask says they are there
                    m[k_idx] = 1
                    m.flush()
                done += len(items)
                if on_batch is not None:
                    on_batch(done, len(todo))
        return done


class _CameraFrames(torch.utils.data.Dataset):
    """(episode, camera, frame) items → (3, S, S) uint8 frames, for cache filling."""

    def __init__(self, refs: Sequence[EpisodeRef], size: int, items: list[tuple[int, str, int]]) -> None:
        self.frames = FrameDataset(refs, [], size, [])
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitems__(self, js: Sequence[int]) -> tuple[torch.Tensor, list[tuple[int, str, int]]]:
        """A batch decoded into one buffer: ((B, 3, S, S) uint8, its items)."""
        s = self.frames.size
        buf = frame_buffer((len(js), 1, s, s, 3))
        arr = buf.numpy()
        for row, j in enumerate(js):
            i, cam, k = self.items[j]
            self.frames.load(i, k, [cam], out=arr[row])
        return buf[:, 0].permute(0, 3, 1, 2), [self.items[j] for j in js]


# --- report and clear -------------------------------------------------------------------------


# Every name the cache writes in `v1/`: an entry's three files and their temps (TMP_PREFIX, a pid,
# the final name); `cache info|clear` touch nothing else.
_CACHE_FILE = re.compile(r"(?:" + re.escape(TMP_PREFIX) + r"\d+-)?[0-9a-f]{40}(?:\.mask\.npy|\.npy|\.json)")


def cache_files(root: str | Path | None = None) -> list[Path]:
    """The files under `root/v1/`, every one of them a name the cache writes (a plain file, not a
    link); a folder holding anything else (or a `v1` that is a link or a file) is no feature cache:
    a ModelError naming the first stranger, so `clear` removes nothing of a folder named by mistake."""
    folder = FeatureCache(root).dir
    if folder.is_symlink():
        raise ModelError(folder, "is a symbolic link, not a feature cache folder; nothing touched")
    if not folder.exists():
        return []
    if not folder.is_dir():
        raise ModelError(folder, "is not a folder, so not a feature cache; nothing touched")
    files = []
    with os.scandir(folder) as entries:
        for e in entries:
            if not (_CACHE_FILE.fullmatch(e.name) and e.is_file(follow_symlinks=False)):
                kind = "link" if e.is_symlink() else "folder" if e.is_dir(follow_symlinks=False) else "file"
                name = e.name if len(e.name) <= 80 else e.name[:80] + "…"
                raise ModelError(
                    folder,
                    f"not a feature cache: holds the {kind} {name!r}, which the cache never writes; nothing touched",
                )
            files.append(Path(e.path))
    return sorted(files)


def cache_report(root: str | Path | None = None) -> dict[str, Any]:
    """Entries, frames computed, bytes on disk (sparse files count their allocated blocks) per backbone."""
    cache = FeatureCache(root)
    report: dict[str, Any] = {"path": str(cache.root), "entries": 0, "frames": 0, "bytes": 0, "by_backbone": {}}
    for info in cache_files(root):
        if not info.name.endswith(".json") or info.name.startswith(TMP_PREFIX):
            continue
        feats, mask, _ = cache._paths(info.name[: -len(".json")])
        try:
            meta = json.loads(info.read_text())
            n = int(np.load(mask, mmap_mode="r").sum()) if mask.is_file() else 0
        except (OSError, ValueError):
            meta, n = {}, 0
        backbone = str(meta.get("backbone", "?")) if isinstance(meta, dict) else "?"
        size = sum(p.lstat().st_blocks * 512 for p in (feats, mask, info) if p.is_file())
        b = report["by_backbone"].setdefault(backbone, {"entries": 0, "frames": 0, "bytes": 0})
        for d in (report, b):
            d["entries"] += 1
            d["frames"] += n
            d["bytes"] += size
    return report


def clear_cache(root: str | Path | None = None) -> int:
    """Delete the cache's own files (see `cache_files`; a foreign folder is refused whole) and
    `v1/` once empty; returns the bytes freed."""
    freed = 0
    files = cache_files(root)
    for p in files:
        with contextlib.suppress(FileNotFoundError):  # a run's temp renamed meanwhile
            freed += p.lstat().st_blocks * 512
            p.unlink()
    with contextlib.suppress(FileNotFoundError, OSError):  # not empty: a run writes into it now
        FeatureCache(root).dir.rmdir()
    return freed


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"
