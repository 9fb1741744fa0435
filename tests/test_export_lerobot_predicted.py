"""`mcapprog export lerobot … --predicted`: the model's `/progress/predicted` channel (written by
`predict` with a tiny trained run) becomes lerobot's `sarm_progress.parquet`, value for value,
both into the LeRobot dataset the MCAPs came from and into a new one (`--create`)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import run_app

from mcaptools import contract
from mcaptools.episode.reader import EpisodeReader
from progress_model.predict import predict_episodes


@pytest.fixture(scope="module")
def predicted(tiny_run: Path, sample_lerobot, tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("export-predicted")
    run = tiny_run
    root = tmp / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)  # copy2 keeps mtimes: same source fingerprint
    r = run_app("convert", root, "--out", tmp / "mcap")
    assert r.returncode == 0, r.stderr
    mcaps = tmp / "mcap" / "cabinet"
    files = sorted(mcaps.glob("episode_*.mcap"))
    predict_episodes(run, files, from_start=True)  # not annotated: /progress/predicted only
    return root, mcaps


def _progress(df, ep: int) -> np.ndarray:
    return df[df.episode_index == ep].sort_values("frame_index").progress_sparse.to_numpy()


def test_predicted_channel_exported_into_its_dataset(predicted) -> None:
    root, mcaps = predicted
    r = run_app("export", "lerobot", root, "--from", mcaps, "--predicted")
    assert r.returncode == 0, r.stderr
    assert "from /progress/predicted" in r.stdout
    table = pq.read_table(root / "sarm_progress.parquet")
    assert b"/progress/predicted" in table.schema.metadata[b"progress_source"]
    df = table.to_pandas()
    for ep in (0, 1):
        with EpisodeReader(mcaps / f"episode_{ep}.mcap") as rd:
            assert rd.progress() is None  # no rules' labels: the values can only come from the model
            want = rd.progress(contract.PREDICTED_TOPIC)
        assert want is not None and len(want) == rd.info.frame_count and np.ptp(want) > 0
        np.testing.assert_array_equal(_progress(df, ep), want)


def test_predicted_channel_exported_into_a_new_dataset(predicted, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, mcaps = predicted
    new = tmp_path / "again"
    r = run_app("export", "lerobot", new, "--from", mcaps, "--create", "--predicted")
    assert r.returncode == 0, r.stderr
    ds = LeRobotDataset("local/again", root=new, video_backend="pyav")
    # from the LeRobot copy: derived velocity and no base are not made up as features
    assert "observation.velocity" not in ds.features and "observation.base_velocity" not in ds.features
    df = pq.read_table(new / "sarm_progress.parquet").to_pandas()
    assert len(df) == ds.num_frames
    for ep in (0, 1):
        with EpisodeReader(mcaps / f"episode_{ep}.mcap") as rd:
            np.testing.assert_array_equal(_progress(df, ep), rd.progress(contract.PREDICTED_TOPIC))
