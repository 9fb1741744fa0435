"""Annotated sample episodes for tests, demos and benchmarks: generate → convert → annotate.

Uses the project's own pipeline (mcaptools.sample.generate, mcaptools.convert,
mcaptools.annotate with rules/<task>.toml), so what the model trains on here is what
it would train on from real recordings.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mcaptools.contract import mcap_files_under
from mcaptools.rules.shipped import find_rules

DONE = ".sample-done"


def annotated_sample(
    out: str | Path,
    count: int = 12,
    task: str = "cabinet",
    frames: int | None = None,
    seed: int = 0,
    workers: int = 2,
    sensor_noise: float = 0.0,
    hard: bool = False,
) -> list[Path]:
    """`count` annotated MCAP episodes of `task` under `out` (reused when already complete).

    sensor_noise: camera noise σ; ~32 gives JPEGs of real Mobile ALOHA size (~60 KB), for benchmarks.
    hard: the learning benchmark's profile (see `mcaptools.sample.generate.generate`).
    The annotation must find the scripted boundaries (±2 frames), or this raises.
    """
    from mcaptools.annotate import annotate
    from mcaptools.convert import convert_path
    from mcaptools.sample.generate import generate

    out = Path(out)
    mcap_dir = out / "mcap"
    if not (out / DONE).is_file():
        shutil.rmtree(out, ignore_errors=True)
        truth = generate(
            out / "hdf5",
            count=count,
            task=task,
            frames=frames,
            seed=seed,
            workers=workers,
            sensor_noise=sensor_noise,
            hard=hard,
        )
        # in-process: convert's worker pool forks, and a fork of a process that has run torch's
        # OpenMP threads can deadlock in the child (seen in the test suite); converting is fast
        convert_path(out / "hdf5", mcap_dir, task=task, workers=1)
        results = annotate(mcap_dir, find_rules(task))
        failed = [r for r in results if getattr(r, "failed", False)]
        if failed:
            raise RuntimeError(f"annotating the sample failed: {failed[0]}")
        _check_boundaries(mcap_dir, truth.episodes)
        shutil.rmtree(out / "hdf5")
        (out / DONE).write_text("ok\n")
    return mcap_files_under(mcap_dir)


def annotated_tasks(
    out: str | Path, tasks: Sequence[str], count: int, seed: int = 0, frame_scale: float = 1.0, **kw: Any
) -> list[Path]:
    """`annotated_sample` for each of `tasks`, under out/<task>: all their episodes.

    frame_scale: episode length relative to the task's default (`DEFAULT_FRAMES`), unless `frames` is given.
    """
    from mcaptools.sample.signals import DEFAULT_FRAMES

    fixed = kw.pop("frames", None)
    out_paths: list[Path] = []
    for i, t in enumerate(tasks):
        frames = fixed or (int(frame_scale * DEFAULT_FRAMES[t]) if frame_scale != 1.0 else None)
        out_paths += annotated_sample(Path(out) / t, count, t, seed=seed + i, frames=frames, **kw)
    return out_paths


def _check_boundaries(mcap_dir: Path, truths: Sequence[Any], tolerance: int = 2) -> None:
    """The rules found each scripted action (start, end) within `tolerance` frames."""
    from mcaptools.episode.reader import EpisodeReader

    by_index = {t.index: t for t in truths}
    for path in mcap_files_under(mcap_dir):
        with EpisodeReader(path) as r:
            seg, idx = r.segment, r.info.source_episode
        t = by_index[idx]
        if t.no_end:
            continue
        if (
            seg is None
            or abs(seg.start_frame - t.start_frame) > tolerance
            or abs(seg.end_frame - t.end_frame) > tolerance
        ):
            found = None if seg is None else (seg.start_frame, seg.end_frame)
            raise RuntimeError(f"{path}: annotation {found} misses the scripted action {(t.start_frame, t.end_frame)}")
