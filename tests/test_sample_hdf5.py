"""Generated HDF5 episodes have the Mobile ALOHA recorder's exact layout, read back with h5py/cv2."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from mcaptools.contract import CAMERAS, TASKS
from mcaptools.errors import ConvertError
from mcaptools.sample import TRUTH_FILE, SampleSet, generate
from mcaptools.sample.scenes import SceneRenderer
from mcaptools.sample.signals import DEFAULT_FRAMES, plan_set, script_episode

FRAMES = 120


@pytest.fixture(scope="module")
def jpeg_set(tmp_path_factory: pytest.TempPathFactory) -> SampleSet:
    out = tmp_path_factory.mktemp("hdf5")
    seen: list[int] = []
    sample = generate(out, count=3, task="cabinet", frames=FRAMES, seed=1, workers=2, progress=seen.append)
    assert seen == [1, 2, 3]
    return sample


def test_files_and_truth(jpeg_set: SampleSet) -> None:
    root = jpeg_set.root
    assert sorted(p.name for p in root.iterdir()) == sorted(
        [TRUTH_FILE, "episode_0.hdf5", "episode_1.hdf5", "episode_2.hdf5"]
    )
    data = json.loads((root / TRUTH_FILE).read_text())
    assert data["format"] == "hdf5" and data["task"] == "cabinet" and data["fps"] == 50
    assert [e["index"] for e in data["episodes"]] == [0, 1, 2]
    for e in data["episodes"]:
        assert e["frames"] == FRAMES and e["file"] == f"episode_{e['index']}.hdf5"
        assert 0 < e["start_frame"] < e["end_frame"] < FRAMES
        assert {t["kind"] for t in e["traps"]} <= {"start_spike", "mid_pause", "end_before_start"}
    loaded = SampleSet.load(root)
    assert loaded.episodes == jpeg_set.episodes
    assert loaded.paths == [root / f"episode_{i}.hdf5" for i in range(3)]


def test_compressed_layout(jpeg_set: SampleSet) -> None:
    for path in jpeg_set.paths:
        with h5py.File(path, "r") as f:
            assert f.attrs["sim"] == False  # noqa: E712  (numpy bool)
            assert f.attrs["compress"] == True  # noqa: E712
            assert set(f.keys()) == {"observations", "action", "base_action", "compress_len"}
            assert set(f["observations"].keys()) == {"images", "qpos", "qvel", "effort"}
            for name in ("observations/qpos", "observations/qvel", "observations/effort", "action"):
                ds = f[name]
                assert ds.shape == (FRAMES, 14) and ds.dtype == np.float32 and ds.chunks is None
            assert f["base_action"].shape == (FRAMES, 2) and f["base_action"].dtype == np.float32
            cl = f["compress_len"]
            assert cl.shape == (3, FRAMES) and cl.dtype == np.float32
            lens = cl[()].astype(np.int64)
            widths = {f[f"observations/images/{c}"].shape[1] for c in CAMERAS}
            assert widths == {int(lens.max())}, "one pad width: the longest JPEG over all cameras"
            for ci, cam in enumerate(CAMERAS):
                ds = f[f"observations/images/{cam}"]
                assert ds.dtype == np.uint8 and ds.shape[0] == FRAMES and ds.chunks == (1, ds.shape[1])
                rows = ds[()]
                for t in range(0, FRAMES, 7):
                    n = lens[ci, t]
                    assert rows[t, :2].tobytes() == b"\xff\xd8" and rows[t, n - 2 : n].tobytes() == b"\xff\xd9"
                    assert not rows[t, n:].any(), "zero padding after compress_len"
                    img = cv2.imdecode(rows[t], cv2.IMREAD_COLOR)  # the padded row decodes as is
                    assert img is not None and img.shape == (480, 640, 3)


def test_signals_and_images_match_the_script(jpeg_set: SampleSet) -> None:
    plans = plan_set("cabinet", 3, FRAMES, seed=1)
    for plan, path in zip(plans, jpeg_set.paths):
        sig = script_episode(plan)
        renderer = SceneRenderer("cabinet", sig.scene, plan.seed)
        with h5py.File(path, "r") as f:
            assert np.array_equal(f["observations/qpos"][()], sig.qpos)
            assert np.array_equal(f["observations/qvel"][()], sig.qvel)
            assert np.array_equal(f["observations/effort"][()], sig.effort)
            assert np.array_equal(f["action"][()], sig.action)
            assert np.array_equal(f["base_action"][()], sig.base)
            t = (plan.start + plan.end) // 2
            row = f["observations/images/cam_high"][t]
        decoded = cv2.imdecode(row, cv2.IMREAD_COLOR)
        # Frames go to cv2 unchanged (RGB), so decoding gives back RGB: no channel swap.
        want = renderer.render(t)[0]
        assert np.abs(decoded.astype(int) - want.astype(int)).mean() < 6
        assert np.abs(decoded[..., ::-1].astype(int) - want.astype(int)).mean() > 6


def test_raw_layout(tmp_path: Path) -> None:
    sample = generate(tmp_path, count=1, task="wash_pan", frames=100, raw_images=True, workers=1)
    plan = plan_set("wash_pan", 1, 100, seed=0)[0]
    renderer = SceneRenderer("wash_pan", script_episode(plan).scene, plan.seed)
    with h5py.File(sample.paths[0], "r") as f:
        assert f.attrs["compress"] == False  # noqa: E712
        assert "compress_len" not in f
        for cam in CAMERAS:
            ds = f[f"observations/images/{cam}"]
            assert ds.shape == (100, 480, 640, 3) and ds.dtype == np.uint8
        t = plan.end - 3
        got = [f[f"observations/images/{c}"][t] for c in CAMERAS]
    for g, w in zip(got, renderer.render(t)):
        assert np.array_equal(g, w)


def test_deterministic_given_seed(tmp_path: Path) -> None:
    a = generate(tmp_path / "a", count=2, task="chair", frames=100, seed=4, workers=1, no_end_episodes=[1])
    b = generate(tmp_path / "b", count=2, task="chair", frames=100, seed=4, workers=1, no_end_episodes=[1])
    c = generate(tmp_path / "c", count=1, task="chair", frames=100, seed=5, workers=1)
    assert a.episodes == b.episodes and a.episodes[1].no_end
    for pa, pb in zip(a.paths, b.paths):
        with h5py.File(pa, "r") as fa, h5py.File(pb, "r") as fb:
            for name in (
                "observations/qpos",
                "observations/effort",
                "base_action",
                "compress_len",
                "observations/images/cam_high",
                "observations/images/cam_right_wrist",
            ):
                assert np.array_equal(fa[name][()], fb[name][()]), name
    with h5py.File(a.paths[0], "r") as fa, h5py.File(c.paths[0], "r") as fc:
        assert not np.array_equal(fa["observations/qpos"][()], fc["observations/qpos"][()])


def test_action_length_spread_default_set() -> None:
    for task in TASKS:
        lengths = [p.end - p.start for p in plan_set(task, 6, DEFAULT_FRAMES[task], seed=0)]
        assert (max(lengths) - min(lengths)) / max(lengths) >= 0.3


def test_regenerating_with_fewer_episodes_drops_stale_files(tmp_path: Path) -> None:
    generate(tmp_path, count=2, frames=100, workers=1)
    generate(tmp_path, count=1, frames=100, workers=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([TRUTH_FILE, "episode_0.hdf5"])


def test_refuses_foreign_episode_files_and_bad_arguments(tmp_path: Path) -> None:
    (tmp_path / "episode_7.hdf5").write_bytes(b"not ours")
    with pytest.raises(ConvertError, match="other episode files"):
        generate(tmp_path, count=1, frames=100, workers=1)
    assert (tmp_path / "episode_7.hdf5").read_bytes() == b"not ours"
    with pytest.raises(ConvertError, match="unknown task"):
        generate(tmp_path / "x", task="laundry")
    with pytest.raises(ConvertError, match="frames"):
        generate(tmp_path / "x", frames=20)
    with pytest.raises(ConvertError, match="no_end_episodes"):
        generate(tmp_path / "x", count=2, no_end_episodes=[2])


@pytest.mark.parametrize("task", TASKS)
def test_scene_is_static_outside_the_action(task: str) -> None:
    for plan in plan_set(task, 2, 150, seed=0):
        r = SceneRenderer(task, script_episode(plan).scene, plan.seed)
        before, first, mid = r.render(0), r.render(plan.start - 1), r.render((plan.start + plan.end) // 2)
        after, last = r.render(plan.end), r.render(plan.frames - 1)
        for cam in range(3):
            assert np.array_equal(before[cam], first[cam]), "idle before the start"
            assert np.array_equal(after[cam], last[cam]), "final state after the end"
        assert not np.array_equal(before[0], mid[0]) and not np.array_equal(mid[0], after[0])
        assert not np.array_equal(before[0], after[0]), "start and end states look different"
