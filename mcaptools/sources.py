"""What every source reader hands the converter: one episode's frames and signals."""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from mcaptools import contract
from mcaptools.contract import Signals
from mcaptools.errors import SourceError

# Fallback start time when a file's mtime is not a plausible recording time (e.g. 1970).
DEFAULT_START_NS = 1_704_067_200 * 1_000_000_000  # 2024-01-01T00:00:00Z
_PLAUSIBLE_NS = 978_307_200 * 1_000_000_000  # 2001-01-01


# A JPEG's bytes: bytes, or a view of a memory-mapped source file (no copy).
JpegBytes = bytes | memoryview


class EpisodeSource(Protocol):
    """One source episode, opened. Frames come in blocks so nothing holds a whole episode."""

    path: Path
    source_format: str
    episode_index: int
    frame_count: int
    cameras: tuple[str, ...]
    jpeg_passthrough: bool  # True: iter_jpeg yields the recorded JPEG bytes unchanged
    image_size: tuple[int, int]  # (height, width) of every camera's frames, from the source

    def fingerprint(self) -> str: ...
    def default_start_ns(self) -> int: ...
    def signals(self) -> Signals: ...
    def iter_jpeg(self, camera: str, block: int) -> Iterator[Sequence[JpegBytes]]: ...
    def iter_rgb(self, camera: str, block: int) -> Iterator[Sequence[np.ndarray]]: ...
    def close(self) -> None: ...


class FoundEpisode(Protocol):
    """One episode a format found under a path: where it is, its index, how to open it. Small
    and picklable (it travels to a worker process); opening it reads the source."""

    @property
    def path(self) -> Path: ...  # the episode's file, or the dataset root holding it
    @property
    def index(self) -> int: ...  # the source's episode index (the N of the output episode_<N>.mcap)
    @property
    def inputs(self) -> tuple[Path, ...]: ...  # source files an output must never replace
    def open(self) -> EpisodeSource: ...


class EpisodeFormat(Protocol):
    """A source format package's episodes module (aloha_hdf5.episodes, lerobot_v3.episodes)."""

    def find_episodes(self, path: Path) -> Sequence[FoundEpisode] | None:
        """The episodes under `path` in episode order; None when `path` is not of this format;
        SourceError when it is, but broken."""
        ...


def file_fingerprint(path: Path, extra: str = "") -> str:
    """Cheap, content-sensitive fingerprint: size, mtime and the first and last 64 KiB."""
    st = path.stat()
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}:{extra}".encode())
    with open(path, "rb") as f:
        h.update(f.read(65536))
        if st.st_size > 65536:
            f.seek(max(65536, st.st_size - 65536))
            h.update(f.read(65536))
    return h.hexdigest()[:20]


def start_from_mtime(path: Path, frame_count: int) -> int:
    """Recording start derived from the file's mtime (written when recording ended), whole ms."""
    end_ns = os.stat(path).st_mtime_ns
    start = end_ns - frame_count * contract.FRAME_NS
    if start < _PLAUSIBLE_NS:
        return DEFAULT_START_NS
    return start // 1_000_000 * 1_000_000


def check_finite(path: Path, name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0])
        kind = "NaN" if np.isnan(arr[bad]).any() else "inf"
        raise SourceError(path, f"{kind} in {name} at frame {frame}")


_F32_MAX = float(np.finfo(np.float32).max)
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): C0–CF but DHT,
# JPG and DAC.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def check_numeric_dtype(path: Path, name: str, dtype: np.dtype) -> None:
    """A one-line SourceError unless `dtype` holds real numbers (float or integer)."""
    kind = dtype.kind
    if dtype.names is not None or kind == "V":
        raise SourceError(path, f"{name} has a compound dtype ({dtype}), expected numbers")
    if kind in "SUO":
        raise SourceError(path, f"{name} holds strings or objects ({dtype}), expected numbers")
    if kind == "c":
        raise SourceError(path, f"{name} is complex ({dtype}); refusing to drop the imaginary part")
    if kind not in "fiu":
        raise SourceError(path, f"{name} has dtype {dtype}, expected numbers")


def signal_array(path: Path, name: str, arr: np.ndarray) -> np.ndarray:
    """A source's signal array at its stored precision: float32 (float32 or narrower) or
    float64 (float64, integers). NaN, inf and values beyond float32's range (which every
    reader of the MCAP would turn into inf) are one-line errors; no numpy warning escapes."""
    check_numeric_dtype(path, name, arr.dtype)
    if arr.dtype.kind == "f":
        check_finite(path, name, arr)
        out = arr.astype(np.float32 if arr.dtype.itemsize <= 4 else np.float64, copy=False)
    else:
        out = arr.astype(np.float64)
    if out.dtype == np.float64 and out.size:
        big = np.abs(out) > _F32_MAX
        if big.any():
            at = tuple(int(i) for i in np.argwhere(big)[0])
            raise SourceError(path, f"{name} value {out[at]:.3g} at frame {at[0]} is beyond float32's range")
    return out


def jpeg_frame_header(data: bytes | memoryview) -> tuple[int, int, int] | None:
    """(end offset of the SOF segment's dimensions, height, width) of a JPEG, read from its
    start-of-frame marker without decoding; None if no SOF comes before the scan."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m in _SOF_MARKERS:
            if i + 9 > n:
                return None
            return i + 9, (data[i + 5] << 8) | data[i + 6], (data[i + 7] << 8) | data[i + 8]
        if m in (0xD9, 0xDA):
            return None
        if 0xD0 <= m <= 0xD7 or m == 0x01:
            i += 2
            continue
        i += 2 + ((data[i + 2] << 8) | data[i + 3])
    return None


def task_from_path(path: Path) -> str | None:
    """`aloha_mobile_cabinet` → `cabinet`; a folder named like a known task → that task.

    A name that starts `aloha_mobile_` but holds more than a task id (`aloha_mobile_cabinet 2`)
    names no task: the id is never cut short at a space or a dot."""
    for part in reversed(path.resolve().parts):
        part = part.removesuffix(".hdf5")
        m = re.search(r"aloha_mobile_(.*)", part)
        if m:
            return m.group(1) if re.fullmatch(r"[a-z0-9_]+", m.group(1)) else None
        if part in contract.TASKS:
            return part
    return None
