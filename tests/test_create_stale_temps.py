"""`export lerobot --create` killed (SIGKILL) mid-build leaves its temp folder
`.mcapprog-tmp-PID-<name>/` beside the target; the next run removes it (issue 25). Only folders
of that exact name whose process is dead: a live process's build and other names stay."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO, run_cli


def test_killed_create_leaves_nothing_after_the_next_run(sample: list[Path], tmp_path: Path) -> None:
    mcaps = tmp_path / "mcap"
    mcaps.mkdir()
    for p in sample[:2]:
        (mcaps / p.name).symlink_to(p)
    target = tmp_path / "new"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mcaptools.cli", "export", "lerobot", str(target), "--from", str(mcaps), "--create"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    temp = tmp_path / f".mcapprog-tmp-{proc.pid}-new"
    deadline = time.monotonic() + 120
    while not (temp / "meta").is_dir() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the export finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert temp.is_dir() and not target.exists()
    live = tmp_path / f".mcapprog-tmp-{os.getpid()}-new"  # this test's process runs: not stale
    live.mkdir()
    other = tmp_path / f".mcapprog-tmp-{proc.pid}-other"  # another target's
    other.mkdir()

    res = run_cli("export", "lerobot", target, "--from", mcaps, "--create")
    assert res.returncode == 0, res.stderr
    assert (target / "sarm_progress.parquet").is_file()
    assert not temp.exists()
    assert live.is_dir() and other.is_dir()
