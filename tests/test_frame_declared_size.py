"""A JPEG frame whose header declares another size than the episode's images (65000×65000) is
refused before it is decoded (issue 25: it decoded with 2.3 GB RSS and exit 0), naming the file,
camera and frame: in train (the dataset's decode), predict and export lerobot --create."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import pytest
from conftest import assert_one_line_error, tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader
from mcaptools.imagesize import declared_size


def forge_frame(f: Path) -> int:
    """Rewrite in place the SOF of a cam_high frame inside the action (one whose JPEG occurs once
    in the file) to declare 65000×65000; returns its index."""
    data = bytearray(f.read_bytes())
    with EpisodeReader(f) as r:
        seg = r.segment
        assert seg is not None
        lo, hi = seg.start_frame, seg.end_frame
        k, jpeg = next((k, j) for k in range(lo + 5, hi) if data.count(j := bytes(r.jpeg("cam_high", k))) == 1)
    at = data.find(jpeg)
    i = 2
    while jpeg[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + struct.unpack(">H", jpeg[i + 2 : i + 4])[0]
    data[at + i + 5 : at + i + 9] = struct.pack(">HH", 65000, 65000)
    f.write_bytes(data)
    with EpisodeReader(f) as r:
        assert declared_size(bytes(r.jpeg("cam_high", k))) == (65000, 65000)
    return k


@pytest.fixture
def forged(sample: list[Path], tmp_path: Path) -> tuple[Path, int]:
    folder = tmp_path / "mcap"
    folder.mkdir()
    for p in sample[:5]:
        shutil.copy2(p, folder / p.name)
    return folder, forge_frame(folder / sample[0].name)


def run(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, res.stderr


def test_predict_refuses_the_frame(forged: tuple[Path, int], tiny_run: Path) -> None:
    folder, k = forged
    ep = sorted(folder.glob("*.mcap"))[0]
    code, err = run("predict", str(tiny_run), str(ep), "--from-start", "--dry-run")
    assert code == 1, err
    assert_one_line_error(err, ep.name, f"cam_high frame {k}", "declares 65000×65000")


def test_train_refuses_the_frame(forged: tuple[Path, int], tmp_path: Path) -> None:
    folder, k = forged
    args = tiny_train_args(folder, tmp_path / "run", tmp_path / "cache", "--epochs", "1", "--cameras", "cam_high")
    code, err = run(*args, "--samples-per-episode", "1", "--val-fraction", "0", "--test-fraction", "0")
    assert code == 1, err
    assert_one_line_error(err, f"frame {k}", "declares 65000×65000")


def test_export_create_refuses_the_frame(forged: tuple[Path, int], tmp_path: Path) -> None:
    folder, k = forged
    code, err = run("export", "lerobot", str(tmp_path / "new"), "--from", str(folder), "--create")
    assert code == 1, err
    assert_one_line_error(err, f"cam_high frame {k}", "declares 65000×65000")
    assert not (tmp_path / "new").exists()


def test_a_frame_augment_copy_refuses_the_frame_undecoded(forged: tuple[Path, int]) -> None:
    from dataclasses import replace

    from progress_model.dataset import FrameDataset, find_episodes
    from progress_model.errors import ModelError

    folder, k = forged
    ep = sorted(folder.glob("*.mcap"))[0]
    (ref,) = find_episodes([str(ep)], ["cam_high"])
    with pytest.raises(ModelError, match="declares 65000×65000"):  # the copy, as the recording, refuses it
        FrameDataset([replace(ref, look=1)], ["cam_high"], 64, []).load(0, k)
