"""Temp files beside targets: a killed run's are removed, a running writer's are left alone."""

from __future__ import annotations

import subprocess
from pathlib import Path

from mcaptools.atomic import TMP_PREFIX, atomic_write, remove_stale_temps, temp_path_for


def test_stale_temps_of_dead_writers_only(tmp_path: Path) -> None:
    dead_pid = subprocess.Popen(["true"])
    dead_pid.wait()
    live = subprocess.Popen(["sleep", "30"])
    try:
        stale = tmp_path / f"{TMP_PREFIX}{dead_pid.pid}-episode_0.mcap"
        busy = tmp_path / f"{TMP_PREFIX}{live.pid}-episode_1.mcap"
        odd = tmp_path / f"{TMP_PREFIX}notapid-episode_2.mcap"
        for p in (stale, busy, odd):
            p.write_bytes(b"partial")
        keep = tmp_path / "episode_0.mcap"
        keep.write_bytes(b"the user's file")
        remove_stale_temps(tmp_path)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([busy.name, keep.name])
    finally:
        live.kill()
        live.wait()


def test_atomic_write_leaves_old_file_on_error(tmp_path: Path) -> None:
    target = tmp_path / "report.csv"
    target.write_text("old")
    try:
        with atomic_write(target) as f:
            f.write(b"half")
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    assert target.read_text() == "old"
    assert not temp_path_for(target).exists()
