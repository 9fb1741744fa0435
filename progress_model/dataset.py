"""Training data straight from annotated MCAP episodes: no export step, no frame copies.

Only frames inside the annotated action [t_S, t_E] are used, labelled p = (t − t_S)/(t_E − t_S).
Frames are read with `EpisodeReader.jpeg` (one pread each) and decoded with cv2, at a
reduced JPEG scale when the target size allows. Readers open their file lazily per
process, so the datasets work with DataLoader workers.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import multiprocessing.context
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

from mcaptools.contract import mcap_files_under
from mcaptools.errors import McapprogError
from mcaptools.imagesize import size_mismatch
from progress_model.augment import Look, apply_look
from progress_model.config import Sampling
from progress_model.errors import ModelError

# --- episodes ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeRef:
    """What training needs to know about one annotated episode."""

    path: str
    task: str
    frame_count: int
    start: int  # t_S, first frame of the action
    end: int  # t_E, last frame of the action (inclusive)
    image_digest: str
    cameras: tuple[str, ...]
    image_size: tuple[int, int]  # height, width
    color_order: str  # channel order cv2.imdecode returns for this file's JPEGs
    look: int = 0  # 0: the recorded frames; k ≥ 1: training's augmented copy k (progress_model.augment)

    @property
    def length(self) -> int:
        return self.end - self.start + 1

    @property
    def frames(self) -> np.ndarray:
        """Frame indices of the action, t_S..t_E."""
        return np.arange(self.start, self.end + 1)

    def labels(self, frames: np.ndarray) -> np.ndarray:
        """Progress of frames (absolute indices): linear from 0 at t_S to 1 at t_E."""
        return ((np.asarray(frames) - self.start) / (self.end - self.start)).astype(np.float32)


def look_of(ref: EpisodeRef, camera: str) -> Look | None:
    """The look of a camera's frames in `ref` (None for the recorded frames, copy 0)."""
    return Look.draw(ref.image_digest, camera, ref.look) if ref.look else None


def with_copies(refs: list[EpisodeRef], copies: int) -> list[EpisodeRef]:
    """`refs`, then their copy 1, …, then their copy `copies` (so refs[i + k·len(refs)] is copy k of refs[i])."""
    return refs + [replace(r, look=k) for k in range(1, copies + 1) for r in refs]


def _mcap_files(sources: str | Path | Sequence[str | Path]) -> list[Path]:
    items = [sources] if isinstance(sources, (str, Path)) else list(sources)
    files: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files.extend(mcap_files_under(p))
        elif p.is_file():
            files.append(p)
        else:
            raise ModelError(p, "no such file or folder")
    return files


def _note_duplicate(path: str, first: str) -> None:
    print(f"note: {path}: same images as {first}; skipped (a copy? each episode is used once)", file=sys.stderr)


def find_episodes(
    sources: str | Path | Sequence[str | Path],
    cameras: Sequence[str],
    on_duplicate: Callable[[str, str], None] | None = _note_duplicate,
) -> list[EpisodeRef]:
    """The annotated episodes among `sources` (folders of .mcap files, or files).

    Unannotated episodes are skipped; none annotated, or an episode without one of
    `cameras`, is a ModelError (an unreadable episode: its EpisodeError). Each episode counts once: the same file reached twice (overlapping
    folders, symlinks) is dropped silently, a copy (same image digest) with `on_duplicate(path,
    first_path)` (a note on stderr by default), so no copy can land on both sides of a split.
    """
    from mcaptools.episode.reader import EpisodeReader

    files, seen_files = [], set()
    for f in _mcap_files(sources):
        real = os.path.realpath(f)
        if real not in seen_files:
            seen_files.add(real)
            files.append(f)
    by_digest: dict[str, str] = {}
    where = sources if isinstance(sources, (str, Path)) else (files[0].parent if files else None)
    if not files:
        raise ModelError(where, "no .mcap episodes found")
    refs: list[EpisodeRef] = []
    for f in files:
        with EpisodeReader(f) as r:  # its EpisodeError names the file: the user sees it as it is
            info, seg = r.info, r.segment
        if seg is None:
            continue
        if info.image_digest in by_digest:
            if on_duplicate is not None:
                on_duplicate(os.path.abspath(f), by_digest[info.image_digest])
            continue
        by_digest[info.image_digest] = os.path.abspath(f)
        lacking = [c for c in cameras if c not in info.cameras]
        if lacking:
            raise ModelError(f, f"has cameras {','.join(info.cameras)}; lacks requested {','.join(lacking)}")
        if not 0 <= seg.start_frame < seg.end_frame < info.frame_count:
            raise ModelError(
                f, f"bad annotation: segment {seg.start_frame}..{seg.end_frame} of {info.frame_count} frames"
            )
        refs.append(
            EpisodeRef(
                path=os.path.abspath(f),
                task=info.task,
                frame_count=info.frame_count,
                start=seg.start_frame,
                end=seg.end_frame,
                image_digest=info.image_digest,
                cameras=tuple(info.cameras),
                image_size=(int(info.image_size[0]), int(info.image_size[1])),
                color_order=info.color_order,
            )
        )
    if not refs:
        raise ModelError(where, f"no annotated episodes among {len(files)} .mcap files (run annotate first)")
    return refs


def find_training_episodes(sources: str | Path | Sequence[str | Path], cameras: Sequence[str]) -> list[EpisodeRef]:
    """find_episodes; where an episode lacks a requested camera and the episodes' camera sets
    differ (e.g. stationary ALOHA's cam_low, a sim's top), the error asks for --cameras by name."""
    try:
        return find_episodes(sources, cameras)
    except ModelError as e:
        if "lacks requested" not in e.cause:
            raise
        from mcaptools.episode.reader import EpisodeReader

        sets = set()
        for f in _mcap_files(sources):
            with contextlib.suppress(McapprogError), EpisodeReader(f) as r:
                sets.add(tuple(r.info.cameras))
        if len(sets) < 2:
            raise
        common = [c for c in next(iter(sets)) if all(c in s for s in sets)]
        ask = (
            f"pass --cameras with names every episode has: {','.join(common)}"
            if common
            else "no camera is in every episode"
        )
        raise ModelError(e.path, f"{e.cause}; the episodes' camera sets differ ({len(sets)} sets): {ask}") from e


# --- splits -----------------------------------------------------------------------------------


def make_split(refs: Sequence[EpisodeRef], seed: int, val_fraction: float, test_fraction: float) -> dict[str, Any]:
    """Split by episode, per task (each task in every split it has enough episodes for), seeded."""
    rng = np.random.default_rng(seed)
    split: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    by_task: dict[str, list[str]] = {}
    for r in sorted(refs, key=lambda r: r.path):
        by_task.setdefault(r.task, []).append(r.path)
    for task in sorted(by_task):
        paths = [by_task[task][i] for i in rng.permutation(len(by_task[task]))]
        n = len(paths)
        n_test = max(1, round(n * test_fraction)) if test_fraction > 0 and n >= 3 else 0
        n_val = max(1, round(n * val_fraction)) if val_fraction > 0 and n - n_test >= 3 else 0
        split["test"] += sorted(paths[:n_test])
        split["val"] += sorted(paths[n_test : n_test + n_val])
        split["train"] += sorted(paths[n_test + n_val :])
    return {"seed": seed, "val_fraction": val_fraction, "test_fraction": test_fraction, **split}


def load_split(path: str | Path, refs: Sequence[EpisodeRef]) -> dict[str, Any]:
    """A split file ({"train": [...], "val": [...], "test": [...]}) checked against `refs`."""
    path = Path(path)
    try:
        split = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ModelError(path, f"unreadable split file: {e}") from e
    except RecursionError:  # json's parser recurses per nesting level (5 000 `[` exhaust it)
        raise ModelError(path, "unreadable split file: nested too deeply") from None
    if not isinstance(split, dict) or not isinstance(split.get("train"), list):
        raise ModelError(path, "not a split file (needs a 'train' list)")
    by_path = {r.path: r for r in refs} | {str(Path(r.path).resolve()): r for r in refs}
    owner: dict[str, tuple[str, str]] = {}  # image digest → (part, path)
    for part in ("train", "val", "test"):
        split.setdefault(part, [])
        if not isinstance(split[part], list) or not all(isinstance(p, str) for p in split[part]):
            raise ModelError(path, f"'{part}' must be a list of episode paths")
        for p in split[part]:
            if p not in by_path:
                raise ModelError(path, f"{part} episode {p} is not among the annotated episodes")
            digest = by_path[p].image_digest
            if digest in owner:
                other_part, other = owner[digest]
                same = "is listed twice" if other == p else f"has the same images as {other_part} episode {other}"
                raise ModelError(path, f"{part} episode {p} {same}: train, val and test must be disjoint")
            owner[digest] = (part, p)
    return split


def select(refs: Sequence[EpisodeRef], paths: Sequence[str]) -> list[EpisodeRef]:
    by_path = {r.path: r for r in refs} | {str(Path(r.path).resolve()): r for r in refs}
    return [by_path[p] for p in paths]


# --- sampling ---------------------------------------------------------------------------------


def sample_indices(rng: np.random.Generator, ref: EpisodeRef, s: Sampling) -> np.ndarray:
    """Frame indices (absolute, increasing) of one training sequence from `ref`'s action."""
    start, end = ref.start, ref.end
    if s.segments and rng.random() < s.segment_prob:
        min_len = min(s.min_segment, ref.length)
        seg_start = int(rng.integers(start, end - min_len + 2))
        seg_len = int(rng.integers(min_len, end - seg_start + 2))
        start, end = seg_start, seg_start + seg_len - 1
    frames = np.arange(start, end + 1)[:: max(1, s.base_stride)]
    if s.vfr and len(frames) > 1:
        n_parts = int(rng.integers(1, min(s.vfr_max_parts, len(frames)) + 1))
        cuts = np.sort(rng.choice(np.arange(1, len(frames)), size=n_parts - 1, replace=False))
        parts = np.split(frames, cuts)
        frames = np.concatenate([p[:: int(rng.integers(1, s.vfr_max_stride + 1))] for p in parts])
    if s.max_len and len(frames) > s.max_len:
        frames = frames[: s.max_len]
    return frames


# --- decoding ---------------------------------------------------------------------------------

_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))


def decode_flag(image_hw: tuple[int, int], size: int) -> int:
    """The largest JPEG reduction that still leaves both sides ≥ `size` (decode less, then resize)."""
    h, w = image_hw
    for factor, flag in _REDUCED:
        if h // factor >= size and w // factor >= size:
            return flag
    return cv2.IMREAD_COLOR


# Bumped whenever decode_frame's output for the same bytes changes (cache keys include it).
DECODE_VERSION = "1"


def decode_frame(
    data: bytes,
    size: int,
    flag: int,
    color_order: str = "RGB",
    out: np.ndarray | None = None,
    image_hw: tuple[int, int] | None = None,
    look: Look | None = None,
) -> np.ndarray:
    """JPEG bytes → RGB uint8 (size, size, 3); the whole view is resized to a square (no crop).
    With `look` (a --frame-augment copy) the frame is first made into the copy's own JPEG
    (`augment.apply_look`), after the size check, so a lying header is refused undecoded either way.

    With `out` (a contiguous (size, size, 3) uint8 array) the frame is written there, not copied.
    With `image_hw` (the episode's image size) a JPEG whose header declares another size is refused
    before it is decoded (imdecode allocates what the header says).
    """
    if image_hw is not None:
        why = size_mismatch(data, image_hw)
        if why is not None:
            raise ModelError(None, f"JPEG frame {why}")
    if look is not None:
        data = apply_look(data, look)
    from mcaptools.jpeg import imdecode

    img = imdecode(data, flag)
    if img is None:
        raise ModelError(None, "empty JPEG payload" if not data else "undecodable JPEG frame")
    if out is None:
        out = np.empty((size, size, 3), np.uint8)
    if img.shape[0] != size or img.shape[1] != size:
        cv2.resize(img, (size, size), dst=out, interpolation=cv2.INTER_AREA)
    else:
        out[...] = img
    if color_order.upper() == "BGR":  # the file's arrays went to cv2 as BGR: imdecode gives BGR
        cv2.cvtColor(out, cv2.COLOR_BGR2RGB, dst=out)
    return out


def frame_buffer(shape: tuple[int, ...]) -> torch.Tensor:
    """An uint8 batch buffer; in a DataLoader worker it is made in shared memory straight away,
    so frames are decoded into the memory the main process receives (no collate or IPC copy)."""
    buf = torch.empty(shape, dtype=torch.uint8)
    if get_worker_info() is not None:
        buf.share_memory_()
    return buf


def identity_collate(batch: Any) -> Any:
    """collate_fn for datasets whose `__getitems__` already returns a whole batch."""
    return batch


def normalize(frames: torch.Tensor) -> torch.Tensor:
    """uint8 RGB (…, 3, H, W) → ImageNet-normalised float32 (what the torchvision backbones expect)."""
    from progress_model.model import IMAGENET_MEAN, IMAGENET_STD

    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (frames.float() / 255.0 - mean) / std


def worker_init(_: int) -> None:
    """DataLoader worker setup: one thread each, so workers don't fight over the cores."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def worker_context() -> multiprocessing.context.BaseContext:
    """Start method for DataLoader workers (mcaptools.workers), this module preloaded: this
    module imports torch and cv2, so it is the forkserver, whose workers start in milliseconds."""
    from mcaptools.workers import worker_context as policy

    return policy(["progress_model.dataset"])


def frame_loader(ds: Dataset, batch_size: int, num_workers: int = 0, **kw: Any) -> DataLoader:
    """A DataLoader over a FrameDataset: batches as decoded (identity collate), safe workers."""
    return DataLoader(ds, batch_size=batch_size, collate_fn=identity_collate, **loader_options(num_workers), **kw)


def loader_options(num_workers: int) -> dict[str, Any]:
    """DataLoader keyword arguments for `num_workers` workers (see worker_context)."""
    if num_workers <= 0:
        return {"num_workers": 0}
    return {"num_workers": num_workers, "worker_init_fn": worker_init, "multiprocessing_context": worker_context()}


class _Readers:
    """EpisodeReaders opened lazily, once per process (a forked worker opens its own)."""

    def __init__(self, paths: Sequence[str]) -> None:
        self.paths = list(paths)
        self._pid = -1
        self._open: dict[int, Any] = {}

    def get(self, i: int) -> Any:
        from mcaptools.episode.reader import EpisodeReader

        if self._pid != os.getpid():
            self._open, self._pid = {}, os.getpid()
        if i not in self._open:
            self._open[i] = EpisodeReader(self.paths[i])
        return self._open[i]

    def __getstate__(self) -> dict[str, Any]:
        return {"paths": self.paths, "_pid": -1, "_open": {}}


class FrameDataset(Dataset):
    """Single multiview frames: item i → (V, 3, S, S) uint8 RGB (or normalised float).

    `__getitems__` decodes a whole batch into one buffer, (B, V, 3, S, S) in channels-last memory
    (what the bf16 backbones want anyway), so a DataLoader over it needs
    `collate_fn=identity_collate` (`frame_loader` sets it up).
    """

    def __init__(
        self,
        refs: Sequence[EpisodeRef],
        cameras: Sequence[str],
        size: int,
        items: Sequence[tuple[int, int]],  # (episode index into refs, absolute frame index)
        normalized: bool = False,
    ) -> None:
        self.refs = list(refs)
        self.cameras = tuple(cameras)
        self.size = size
        self.items = list(items)
        self.normalized = normalized
        self.readers = _Readers([r.path for r in self.refs])
        self.flags = [decode_flag(r.image_size, size) for r in self.refs]

    def __len__(self) -> int:
        return len(self.items)

    def load(
        self, ep: int, frame: int, cameras: Sequence[str] | None = None, out: np.ndarray | None = None
    ) -> np.ndarray:
        """(V, S, S, 3) uint8 RGB for one frame of episode `ep` (written into `out` if given)."""
        reader, ref = self.readers.get(ep), self.refs[ep]
        cams = cameras or self.cameras
        if out is None:
            out = np.empty((len(cams), self.size, self.size, 3), np.uint8)
        try:
            for v, c in enumerate(cams):
                look = look_of(ref, c)
                decode_frame(
                    reader.jpeg(c, frame), self.size, self.flags[ep], ref.color_order, out[v], ref.image_size, look
                )
        except McapprogError as e:
            raise ModelError(e.path or ref.path, f"frame {frame}: {e.cause}") from e
        return out

    def _finish(self, x: torch.Tensor) -> torch.Tensor:
        return normalize(x) if self.normalized else x

    def __getitem__(self, i: int) -> torch.Tensor:
        ep, frame = self.items[i]
        return self._finish(torch.from_numpy(self.load(ep, frame)).permute(0, 3, 1, 2))

    def __getitems__(self, indices: Sequence[int]) -> torch.Tensor:
        buf = frame_buffer((len(indices), len(self.cameras), self.size, self.size, 3))
        arr = buf.numpy()
        for j, i in enumerate(indices):
            ep, frame = self.items[i]
            self.load(ep, frame, out=arr[j])
        return self._finish(buf.permute(0, 1, 4, 2, 3))


class SequenceDataset(Dataset):
    """Frame sequences for training without the cache.

    A batch (`__getitems__`, with `collate_fn=identity_collate`) is *packed*: the frames of all its
    sequences one after the other, so no memory or backbone time goes to padding:
    {"frames": (ΣT, V, 3, S, S) uint8, "lengths": (B,), "progress": (B, T_max), "mask": (B, T_max)}.
    """

    def __init__(
        self,
        refs: Sequence[EpisodeRef],
        cameras: Sequence[str],
        size: int,
        items: Sequence[tuple[int, np.ndarray]],  # (episode index, absolute frame indices)
    ) -> None:
        self.frames = FrameDataset(refs, cameras, size, [])
        self.items = list(items)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([i])

    def __getitems__(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        f = self.frames
        seqs = [self.items[i] for i in indices]
        lengths = [len(idx) for _, idx in seqs]
        buf = frame_buffer((sum(lengths), len(f.cameras), f.size, f.size, 3))
        arr = buf.numpy()
        row = 0
        for ep, idx in seqs:
            for k in idx:
                f.load(ep, int(k), out=arr[row])
                row += 1
        progress, mask = pad_labels([f.refs[ep].labels(idx) for ep, idx in seqs])
        return {
            "frames": buf.permute(0, 1, 4, 2, 3),
            "lengths": torch.tensor(lengths),
            "progress": progress,
            "mask": mask,
        }


def pad_labels(labels: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sequence labels → (B, T_max) padded at the end, and the mask of real steps."""
    t_max = max(len(y) for y in labels)
    out = torch.zeros(len(labels), t_max)
    mask = torch.zeros(len(labels), t_max, dtype=torch.bool)
    for j, y in enumerate(labels):
        out[j, : len(y)] = torch.from_numpy(np.asarray(y, np.float32))
        mask[j, : len(y)] = True
    return out, mask
