"""Small real episode files written through mcaptools' own writer (for format-level tests)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mcaptools import contract
from mcaptools.atomic import atomic_write
from mcaptools.contract import EpisodeInfo, Signals
from mcaptools.episode.writer import EpisodeWriter

START_NS = 1_700_000_000_000_000_000


def make_episode(
    path: Path, frames: int = 120, *, base: bool = True, seed: int = 0
) -> tuple[dict[str, list[bytes]], Signals]:
    """Write an episode of small noise JPEGs and random signals; return what was written."""
    rng = np.random.default_rng(seed)
    jpegs = {
        c: [cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))[1].tobytes() for _ in range(frames)]
        for c in contract.CAMERAS
    }
    arrays = [rng.standard_normal((frames, 14)).astype(np.float32) for _ in range(4)]
    signals = Signals(*arrays, base=rng.standard_normal((frames, 2)).astype(np.float32) if base else None)
    with atomic_write(path) as f:
        w = EpisodeWriter(f, START_NS, contract.CAMERAS)
        for s in range(0, frames, 50):
            for c in contract.CAMERAS:
                w.write_images(c, jpegs[c][s : s + 50])
        w.write_signals(signals)
        w.finish(
            EpisodeInfo(
                task="cabinet",
                source_path=str(path),
                source_format="hdf5",
                source_fingerprint="test",
                source_episode=0,
                frame_count=frames,
                start_time_ns=START_NS,
                image_digest="",
                converter_version="test",
                absent=() if base else ("base_velocity",),
            )
        )
    return jpegs, signals
