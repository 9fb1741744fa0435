"""A short generated LeRobot v3.0 set reads back through lerobot itself, offline."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import av
import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec -> PyAV fallback

from mcaptools.contract import CAMERAS, JOINT_NAMES  # noqa: E402
from mcaptools.errors import ConvertError  # noqa: E402
from mcaptools.lerobot_v3.writer import LeRobotWriter  # noqa: E402
from mcaptools.sample import TRUTH_FILE, SampleSet, generate, repo_id_for  # noqa: E402
from mcaptools.sample.signals import plan_set, script_episode  # noqa: E402

FRAMES = 100
TASK = "elevator"
REPO = repo_id_for(TASK)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> SampleSet:
    out = tmp_path_factory.mktemp("lerobot") / "aloha_mobile_elevator"
    return generate(out, count=2, task=TASK, fmt="lerobot", frames=FRAMES, seed=2, no_end_episodes=[1])


def test_metadata(dataset: SampleSet) -> None:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(REPO, root=dataset.root)
    assert meta.total_episodes == 2 and meta.total_frames == 2 * FRAMES
    assert meta.fps == 50 and meta.robot_type == "aloha"
    video_keys = [f"observation.images.{c}" for c in CAMERAS]
    user = {k for k in meta.features if k not in {"timestamp", "frame_index", "episode_index", "index", "task_index"}}
    assert user == {"observation.state", "observation.effort", "action", *video_keys}
    for key in ("observation.state", "observation.effort", "action"):
        ft = meta.features[key]
        assert ft["dtype"] == "float32" and tuple(ft["shape"]) == (14,) and list(ft["names"]) == list(JOINT_NAMES)
    for key in video_keys:
        assert meta.features[key]["dtype"] == "video" and tuple(meta.features[key]["shape"]) == (480, 640, 3)
    assert [int(n) for n in meta.episodes["length"]] == [FRAMES, FRAMES]


def test_frames_read_back(dataset: SampleSet) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO, root=dataset.root)
    assert len(ds) == 2 * FRAMES and ds.num_episodes == 2
    plans = plan_set(TASK, 2, FRAMES, seed=2, no_end_episodes=[1])
    for ep, plan in enumerate(plans):
        sig = script_episode(plan)
        item = ds[ep * FRAMES + 5]
        assert int(item["episode_index"]) == ep and int(item["frame_index"]) == 5
        assert np.array_equal(item["observation.state"].numpy(), sig.qpos[5])
        assert np.array_equal(item["observation.effort"].numpy(), sig.effort[5])
        assert np.array_equal(item["action"].numpy(), sig.action[5])
        assert tuple(item["observation.images.cam_high"].shape) == (3, 480, 640)
    assert item["task"].startswith("Press the elevator button")


def test_videos_hold_every_frame(dataset: SampleSet) -> None:
    for cam in CAMERAS:
        files = sorted((dataset.root / "videos" / f"observation.images.{cam}").rglob("*.mp4"))
        frames = 0
        for path in files:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                assert stream.codec_context.name in {"libdav1d", "av1", "libaom-av1"}
                frames += sum(1 for _ in container.decode(stream))
        assert frames == 2 * FRAMES, cam


def test_truth_beside_meta(dataset: SampleSet) -> None:
    root = dataset.root
    assert (root / "meta" / "info.json").is_file() and (root / TRUTH_FILE).is_file()
    data = json.loads((root / TRUTH_FILE).read_text())
    assert data["format"] == "lerobot" and data["repo_id"] == REPO
    assert set(data["absent"]) == {"velocity", "base_velocity"}
    assert [e["no_end"] for e in data["episodes"]] == [False, True]
    assert [e["file"] for e in data["episodes"]] == [None, None]
    assert SampleSet.load(root).episodes == dataset.episodes
    assert not any(p.name.startswith(".mcapprog-tmp-") for p in root.parent.iterdir())


def test_refuses_a_non_empty_root(tmp_path: Path) -> None:
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(ConvertError, match="not empty"):
        LeRobotWriter(tmp_path, REPO)
    with pytest.raises(ConvertError, match="hdf5 format only"):
        generate(tmp_path / "new", fmt="lerobot", raw_images=True)
