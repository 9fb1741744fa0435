"""Training on episodes whose camera sets differ asks for --cameras by name."""

from __future__ import annotations

from pathlib import Path

from test_dataset_episodes import write_episode
from typer.testing import CliRunner

from mcaptools.cli import app as mcapprog


def test_differing_camera_sets_ask_for_cameras_by_name(sample: list[Path], tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "mobile.mcap").symlink_to(sample[0])
    static = write_episode(data / "static.mcap", ("cam_high", "cam_low"))
    res = CliRunner().invoke(
        mcapprog,
        [
            "train",
            "--data",
            str(data),
            "--run-dir",
            str(tmp_path / "run"),
            "--backbone",
            "tiny",
            "--weights",
            "none",
            "--cache-dir",
            str(tmp_path / "cache"),
            "--num-workers",
            "0",
            "--no-eval",
        ],
    )
    assert res.exit_code == 1
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0] == (
        f"error: {static}: has cameras cam_high,cam_low; lacks requested cam_left_wrist,cam_right_wrist; "
        "the episodes' camera sets differ (2 sets): pass --cameras with names every episode has: cam_high"
    )
    assert not (tmp_path / "run" / "best.pt").exists()
