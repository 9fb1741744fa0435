"""LeRobot datasets as found in the wild: joints mapped by name (right arm first, nested or
`{"motors"}` names), no effort (absent, not zeros), image features and their size, episodes looked
up by index in a filtered episodes table."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import assert_one_line_error, run_app

from mcaptools import contract
from mcaptools.convert import convert_path
from mcaptools.episode.jointstates import decode_joints
from mcaptools.episode.reader import EpisodeReader
from mcaptools.errors import SourceError
from mcaptools.lerobot_v3.reader import joint_columns
from mcaptools.sample.generate import generate


def _convert(root: Path, out: Path) -> EpisodeReader:
    batch = convert_path(root, out)
    assert not batch.failed, batch.failed
    return EpisodeReader(out / "cabinet" / "episode_0.mcap")


def _parquet(root: Path, key: str) -> np.ndarray:
    table = pq.read_table(next((root / "data").rglob("*.parquet")), columns=[key])
    return np.asarray(table[key].to_pylist(), np.float32)


def test_right_arm_first_dataset_is_mapped_by_name(tmp_path: Path) -> None:
    s = generate(tmp_path / "aloha_mobile_cabinet", count=1, frames=100, fmt="lerobot", variant="right_first")
    info = json.loads((s.root / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["names"][0][0] == "right_waist"  # nested, right first
    r = _convert(s.root, tmp_path / "out")
    state = _parquet(s.root, "observation.state")
    sig = r.signals()
    np.testing.assert_array_equal(sig.position[:, :7], state[:, 7:])  # left_* come from the left columns
    np.testing.assert_array_equal(sig.position[:, 7:], state[:, :7])
    np.testing.assert_array_equal(sig.action[:, 0], _parquet(s.root, "action")[:, 7])
    np.testing.assert_array_equal(sig.effort[:, 13], _parquet(s.root, "observation.effort")[:, 6])


def test_dataset_without_effort_lists_it_absent(tmp_path: Path) -> None:
    s = generate(tmp_path / "aloha_mobile_cabinet", count=1, frames=100, fmt="lerobot", variant="no_effort")
    r = _convert(s.root, tmp_path / "out")
    assert r.info.absent == ("joint_effort", "base_velocity") and "joint_effort" not in r.info.derived
    msgs = r.iter_topic(contract.JOINT_STATES_TOPIC)
    assert decode_joints(msgs, ("position", "velocity")) is not None  # no effort field written at all
    assert r.signals().effort is None


def test_image_features_are_read_and_set_image_size(tmp_path: Path) -> None:
    s = generate(tmp_path / "aloha_mobile_cabinet", count=1, frames=100, fmt="lerobot", variant="images")
    assert not (s.root / "videos").exists()
    r = _convert(s.root, tmp_path / "out")
    assert r.info.image_size == (240, 320) and r.info.cameras == contract.CAMERAS
    stored = pq.read_table(next((s.root / "data").rglob("*.parquet")), columns=["observation.images.cam_high"])
    png = stored["observation.images.cam_high"][10].as_py()["bytes"]
    truth = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    got = cv2.imdecode(np.frombuffer(r.jpeg("cam_high", 10), np.uint8), cv2.IMREAD_COLOR)
    if r.info.color_order == "BGR":  # encoded as viewers expect (true colours): cv2 hands back BGR
        got = cv2.cvtColor(got, cv2.COLOR_BGR2RGB)
    assert got.shape == (240, 320, 3) and np.abs(got.astype(int) - truth).mean() < 4


def test_episode_found_by_index_in_a_filtered_episodes_table(sample_lerobot, tmp_path: Path) -> None:
    root = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)
    eps = next((root / "meta" / "episodes").rglob("*.parquet"))
    table = pq.read_table(eps)
    pq.write_table(table.filter(np.asarray(table["episode_index"].to_pylist()) != 0), eps)  # episode 1 at row 0
    batch = convert_path(root, tmp_path / "out")
    assert [(r.job.episode, r.status) for r in batch.results] == [(1, "converted")], batch.failed
    ref = convert_path(sample_lerobot.root, tmp_path / "ref", episodes={1})
    assert not ref.failed
    got = EpisodeReader(tmp_path / "out" / "cabinet" / "episode_1.mcap")
    want = EpisodeReader(tmp_path / "ref" / "cabinet" / "episode_1.mcap")
    assert got.info.image_digest == want.info.image_digest and got.info.frame_count == want.info.frame_count
    np.testing.assert_array_equal(got.signals().position, want.signals().position)


def test_joint_names_in_every_style_map_onto_the_contract(tmp_path: Path) -> None:
    right_first = list(contract.JOINT_NAMES[7:] + contract.JOINT_NAMES[:7])
    want = np.array([7 + i for i in range(7)] + list(range(7)))
    for names in (right_first, {"motors": right_first}, [right_first]):
        np.testing.assert_array_equal(joint_columns(tmp_path, "observation.state", {"names": names}), want)
    assert joint_columns(tmp_path, "observation.state", {"names": None}) is None
    with pytest.raises(SourceError, match="do not map onto the 14 ALOHA joints"):
        joint_columns(tmp_path, "observation.state", {"names": [f"motor_{i}" for i in range(14)]})


def test_unmappable_joint_names_are_one_line(sample_lerobot, tmp_path: Path) -> None:
    root = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.state"]["names"] = [f"motor_{i}" for i in range(14)]
    info_path.write_text(json.dumps(info))
    res = run_app("convert", root, "--out", tmp_path / "out")
    assert res.returncode != 0
    assert_one_line_error(res.stderr, "observation.state names motor_0", "do not map onto the 14 ALOHA joints")
    assert not list((tmp_path / "out").rglob("*.mcap"))
