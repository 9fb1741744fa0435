"""Annotated sample episodes for tests, demos and benchmarks: generate → convert → annotate.

Uses the project's own pipeline (mcaptools.sample.generate, mcaptools.convert,
mcaptools.annotate with rules/<task>.toml), so what the model trains on here is what
it would train on from real recordings.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from progress_model.model import REPO

DONE = ".sample-done"


def annotated_sample(
    out: str | Path,
    count: int = 12,
    task: str = "cabinet",
    frames: int | None = None,
    seed: int = 0,
    workers: int = 2,
    sensor_noise: float = 0.0,
) -> list[Path]:
    """`count` annotated MCAP episodes of `task` under `out` (reused when already complete).

    sensor_noise: camera noise σ; ~32 gives JPEGs of real Mobile ALOHA size (~60 KB), for benchmarks.
    """
    from mcaptools.annotate import annotate
    from mcaptools.convert import convert_path
    from mcaptools.sample.generate import generate

    out = Path(out)
    mcap_dir = out / "mcap"
    if not (out / DONE).is_file():
        shutil.rmtree(out, ignore_errors=True)
        generate(out / "hdf5", count=count, task=task, frames=frames, seed=seed, workers=workers, sensor_noise=sensor_noise)
        # in-process: convert's worker pool forks, and a fork of a process that has run torch's
        # OpenMP threads can deadlock in the child (seen in the test suite); converting is fast
        convert_path(out / "hdf5", mcap_dir, task=task, workers=1)
        results = annotate(mcap_dir, REPO / "rules" / f"{task}.toml")
        failed = [r for r in results if getattr(r, "failed", False)]
        if failed:
            raise RuntimeError(f"annotating the sample failed: {failed[0]}")
        shutil.rmtree(out / "hdf5")
        (out / DONE).write_text("ok\n")
    return sorted(p for p in mcap_dir.rglob("*.mcap") if not p.name.startswith("."))
