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

    def fingerprint(self) -> str: ...
    def default_start_ns(self) -> int: ...
    def signals(self) -> Signals: ...
    def iter_jpeg(self, camera: str, block: int) -> Iterator[Sequence[JpegBytes]]: ...
    def iter_rgb(self, camera: str, block: int) -> Iterator[Sequence[np.ndarray]]: ...
    def close(self) -> None: ...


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
