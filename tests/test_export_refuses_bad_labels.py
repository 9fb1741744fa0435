"""`export lerobot` refuses progress labels that are not finite or outside [0, 1] (issue 25: a NaN
prediction and a forged 7.5 were written with exit 0), naming the episode and the frame, into a
dataset and with --create, and writes nothing."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from conftest import assert_one_line_error, files_under
from typer.testing import CliRunner

from mcaptools import contract
from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader
from mcaptools.episode.rewrite import progress_channel, replace_channels


def set_label(f: Path, frame: int, value: float, topic: str = contract.PROGRESS_TOPIC) -> None:
    with EpisodeReader(f) as r:
        values = r.progress(topic)
        start = r.info.start_time_ns
    if values is None:
        with EpisodeReader(f) as r:
            values = [0.0] * r.info.frame_count
    values = [float(v) for v in values]
    values[frame] = value
    replace_channels(f, drop_topics=[], drop_metadata=[], channels=[progress_channel(topic, values, start)])


def run(*args: str | Path) -> tuple[int, str]:
    res = CliRunner().invoke(app, [str(a) for a in args])
    return res.exit_code, res.stderr


@pytest.mark.parametrize("value", [7.5, float("nan"), -0.5])
def test_create_refuses_the_label(sample: list[Path], tmp_path: Path, value: float) -> None:
    folder = tmp_path / "mcap"
    folder.mkdir()
    for p in sample[:2]:
        shutil.copy2(p, folder / p.name)
    bad = folder / sample[1].name
    set_label(bad, 30, value)
    code, err = run("export", "lerobot", tmp_path / "new", "--from", folder, "--create")
    assert code == 1, err
    assert_one_line_error(err, bad.name, "frame 30", "[0, 1]")
    assert not (tmp_path / "new").exists()


def test_export_into_a_dataset_refuses_a_nan_prediction(sample_lerobot, tmp_path: Path) -> None:
    from mcaptools.convert import convert_path

    root = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)  # copy2 keeps mtimes: same source fingerprint
    assert not convert_path(root, tmp_path / "out").failed
    mcaps = sorted((tmp_path / "out" / "cabinet").glob("*.mcap"))
    for f in mcaps:
        set_label(f, 0, 0.0, contract.PREDICTED_TOPIC)
    set_label(mcaps[1], 12, float("nan"), contract.PREDICTED_TOPIC)
    with EpisodeReader(mcaps[1]) as r:
        ep = r.info.source_episode
    before = files_under(root)
    code, err = run("export", "lerobot", root, "--from", tmp_path / "out" / "cabinet", "--predicted")
    assert code == 1, err
    assert_one_line_error(err, mcaps[1].name, f"episode {ep} frame 12", "nan")
    assert files_under(root) == before
