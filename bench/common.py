"""Shared helpers for the benchmarks: timed subprocesses with peak RSS, medians, a results table."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
MCAPPROG = [PY, "-m", "mcaptools.cli"]
# Camera noise σ for benchmark episodes: JPEGs of about real Mobile ALOHA size (~60 KB at q50,
# ~280 MB per 1500-frame episode), so I/O ratios are measured on realistic byte volumes.
REAL_NOISE = 32.0
# Repetitions of the sub-second whole-process comparisons (the issues ask for medians of at
# least 3). This VM hands freed memory back to the host (virtio-balloon free page reporting),
# so a run whose page-cache pages land on handed-back memory is ~50 % slower, on either side.
SHORT_REPEATS = 5


# Peak RSS is read by a small wrapper process: a child forked straight from the (large)
# benchmark process would count the parent's resident pages until it execs.
_WRAPPER = (
    "import os, resource, subprocess, sys, time\n"
    "t = time.perf_counter()\n"
    "rc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL).returncode\n"
    "wall = time.perf_counter() - t\n"
    "print(rc, wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
)


def run_process(cmd: Sequence[str | Path], env: dict[str, str] | None = None) -> tuple[float, float]:
    """Run a command; return (wall seconds, peak RSS in MB of that process)."""
    p = subprocess.run(
        [PY, "-S", "-c", _WRAPPER, *map(str, cmd)],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
    )
    rc, wall, rss_kb = p.stdout.split()
    if int(rc) != 0 or p.returncode != 0:
        raise SystemExit(f"benchmark command failed ({rc}): {' '.join(map(str, cmd))}\n{p.stderr}")
    return float(wall), int(rss_kb) / 1024


def median_of(n: int, fn: Callable[[], float]) -> float:
    return statistics.median(fn() for _ in range(n))


def interleaved(n: int, *fns: Callable[[], float]) -> list[float]:
    """Medians of n runs of each function, runs interleaved so drift hits all sides alike."""
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(n):
        for i, fn in enumerate(fns):
            samples[i].append(fn())
    return [statistics.median(s) for s in samples]


class Report:
    """Prints one line per check: figure, reference, ratio, bar, PASS/FAIL; exit 1 if any fails."""

    def __init__(self, title: str) -> None:
        self.title = title
        self.failed = False
        print(f"== {title}")

    def ratio(
        self, what: str, value: float, reference: float, bar: float, *, higher_is_better: bool = False, unit: str = "s"
    ) -> None:
        r = value / reference
        ok = r >= bar if higher_is_better else r <= bar
        self.failed |= not ok
        sign = "≥" if higher_is_better else "≤"
        print(
            f"{what}: {value:.3f} {unit} vs {reference:.3f} {unit} → ratio {r:.2f} (bar {sign} {bar}) {'PASS' if ok else 'FAIL'}"
        )

    def limit(self, what: str, value: float, bar: float, unit: str) -> None:
        ok = value <= bar
        self.failed |= not ok
        print(f"{what}: {value:.1f} {unit} (bar ≤ {bar} {unit}) {'PASS' if ok else 'FAIL'}")

    def done(self) -> None:
        if self.failed:
            sys.exit(1)
