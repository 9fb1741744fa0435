"""The feature cache keys an entry on the JPEG bytes the episode holds now, not on the
`image_digest` its metadata claims (issue 25): frames edited after convert get a new entry
instead of reusing the stale features."""

from __future__ import annotations

import shutil
from pathlib import Path

from conftest import tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader
from progress_model.cache import cache_report


def edit_frame(f: Path, camera: str, frame: int) -> None:
    """Change one byte of one frame's JPEG in place (its JFIF density: the metadata stays as it was)."""
    data = bytearray(f.read_bytes())
    with EpisodeReader(f) as r:
        jpeg = bytes(r.jpeg(camera, frame))
        digest = r.info.image_digest
    assert jpeg[6:11] == b"JFIF\x00" and data.count(jpeg) == 1
    at = data.find(jpeg) + 15  # low byte of Xdensity
    data[at] ^= 0x02
    f.write_bytes(data)
    with EpisodeReader(f) as r:
        assert bytes(r.jpeg(camera, frame)) != jpeg and r.info.image_digest == digest


def train(data: Path, run_dir: Path, cache: Path) -> None:
    args = tiny_train_args(data, run_dir, cache, "--epochs", "1", "--cameras", "cam_high", "--samples-per-episode", "1")
    res = CliRunner().invoke(app, [*args, "--val-fraction", "0", "--test-fraction", "0"])
    assert res.exit_code == 0, res.stderr


def test_edited_frames_get_a_new_entry(sample: list[Path], tmp_path: Path) -> None:
    data, cache = tmp_path / "mcap", tmp_path / "cache"
    data.mkdir()
    for p in sample[:3]:
        shutil.copy2(p, data / p.name)
    train(data, tmp_path / "run1", cache)
    assert cache_report(cache)["entries"] == 3
    train(data, tmp_path / "run2", cache)
    assert cache_report(cache)["entries"] == 3  # unchanged files: reused
    with EpisodeReader(data / sample[0].name) as r:
        frames = r.info.frame_count
        unique = next(
            k
            for k in range(frames // 2, frames)
            if (data / sample[0].name).read_bytes().count(bytes(r.jpeg("cam_high", k))) == 1
        )
    edit_frame(data / sample[0].name, "cam_high", unique)
    train(data, tmp_path / "run3", cache)
    assert cache_report(cache)["entries"] == 4
