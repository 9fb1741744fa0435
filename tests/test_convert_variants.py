"""Every HDF5 layout found in the wild (`sample --variant`) converts exactly: recorded JPEG bytes per
camera, signals at their stored precision, cameras / absent / image_size from the source."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import RULES, assert_one_line_error, run_app
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from mcap.reader import make_reader

from mcaptools import contract
from mcaptools.convert import convert_path
from mcaptools.episode.colour import untag
from mcaptools.episode.jointstates import decode_joints
from mcaptools.episode.reader import EpisodeReader
from mcaptools.sample.generate import VARIANTS, SampleSet, generate

FRAMES = 100


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            out.setdefault(channel.topic, []).append(message.data)
    return out


@pytest.fixture(scope="module")
def variants(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[SampleSet, Path]]:
    """One episode of each variant, converted."""
    root = tmp_path_factory.mktemp("variants")
    out: dict[str, tuple[SampleSet, Path]] = {}
    for name in VARIANTS:
        s = generate(root / name / "cabinet", count=1, frames=FRAMES, seed=4, variant=name, workers=1)
        batch = convert_path(s.root, root / "out" / name)
        assert not batch.failed, batch.failed
        out[name] = (s, root / "out" / name / "cabinet" / "episode_0.mcap")
    return out


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_round_trip_is_exact(variants, name: str) -> None:
    sample, mcap = variants[name]
    v = VARIANTS[name]
    msgs = _messages(mcap)
    info = EpisodeReader(mcap).info
    assert info.cameras == v.cameras and info.absent == tuple(v.absent) and info.image_size == (480, 640)
    assert info.derived == {}
    with h5py.File(sample.paths[0], "r") as f:
        if v.raw:
            assert info.source_format == "hdf5-raw"
            for cam in v.cameras:
                frames = f[f"/observations/images/{cam}"][()]
                got = [CompressedImage.FromString(m).data for m in msgs[contract.image_topic(cam)]]
                assert len(got) == FRAMES
                import cv2

                dec = cv2.imdecode(np.frombuffer(got[7], np.uint8), cv2.IMREAD_COLOR)
                if info.color_order == "BGR":  # raw frames are encoded as viewers expect
                    dec = cv2.cvtColor(dec, cv2.COLOR_BGR2RGB)
                assert np.abs(dec.astype(int) - frames[7]).mean() < 6
        else:
            assert info.source_format == "hdf5" and info.jpeg_quality == "passthrough"
            # The producer's own row order, independently of the reader's matching.
            rows_order = sorted(v.cameras) if v.layout.row_order == "alphabetical" else list(v.cameras)
            lens = f["/compress_len"][()].astype(int)
            assert lens.shape[1] == (3 * FRAMES if name == "truncated" else FRAMES)
            for cam in v.cameras:
                rows = f[f"/observations/images/{cam}"][()]
                want = [rows[k, : lens[rows_order.index(cam), k]].tobytes() for k in range(FRAMES)]
                got = [untag(CompressedImage.FromString(m).data) for m in msgs[contract.image_topic(cam)]]
                assert got == want, cam  # byte for byte, once the true-colour ICC tag is taken off
        present = ("position", "velocity") + (("effort",) if v.layout.effort else ())
        joints = decode_joints(
            msgs[contract.JOINT_STATES_TOPIC], present
        )  # None unless every message has exactly these fields
        assert joints is not None
        for i, ds in enumerate(("qpos", "qvel", "effort")[: len(present)]):
            src = f[f"/observations/{ds}"][()]
            assert src.dtype == np.dtype(v.layout.dtype)
            np.testing.assert_array_equal(joints[:, i], src.astype(np.float64))
        assert ("/observations/effort" in f) == v.layout.effort
        if v.layout.dtype == "float64":  # the precision float32 would have lost is kept
            assert (f["/observations/qpos"][()] != f["/observations/qpos"][()].astype(np.float32)).any()
        act = decode_joints(msgs[contract.ACTION_TOPIC], ("position",))
        np.testing.assert_array_equal(act[:, 0], f["/action"][()])
        if v.layout.base is None:
            assert contract.BASE_TOPIC not in msgs and "base_velocity" in info.absent
        else:
            base = np.array(
                [
                    [o.linear_velocity.x, o.angular_velocity.z]
                    for o in map(Odometry.FromString, msgs[contract.BASE_TOPIC])
                ]
            )
            np.testing.assert_array_equal(base, f[f"/{v.layout.base}"][()])
        assert ("sim" in f.attrs) == v.layout.attrs
    sig = EpisodeReader(mcap).signals()
    assert (sig.effort is None) == (not v.layout.effort) and (sig.base is None) == (v.layout.base is None)


def test_compress_data_rows_really_are_alphabetical_and_padded_per_camera(variants) -> None:
    """The sample writes what compress_data.py writes, so the reader's matching is exercised."""
    sample, _ = variants["compress_data"]
    with h5py.File(sample.paths[0], "r") as f:
        widths = {c: f[f"/observations/images/{c}"].shape[1] for c in contract.CAMERA_ORDER}
        lens = f["/compress_len"][()]
        assert f["/observations/images/cam_low"].chunks is None
    assert len(set(widths.values())) == 4
    for r, cam in enumerate(sorted(contract.CAMERA_ORDER)):
        assert lens[r].max() == widths[cam]


def test_mixed_variant_batch_converts_in_one_command(variants, tmp_path: Path) -> None:
    src = tmp_path / "mixed"
    src.mkdir()
    names = ["truncated", "static4", "compress_data", "no_effort", "base_vel", "float64"]
    for i, name in enumerate(names):
        shutil.copy(variants[name][0].paths[0], src / f"episode_{i}.hdf5")
    res = run_app("convert", src, "--out", tmp_path / "out", "--task", "cabinet")
    assert res.returncode == 0, res.stderr
    for i, name in enumerate(names):
        info = EpisodeReader(tmp_path / "out" / "cabinet" / f"episode_{i}.mcap").info
        assert info.cameras == VARIANTS[name].cameras and list(info.absent) == VARIANTS[name].absent


def test_sample_cli_writes_a_variant(tmp_path: Path) -> None:
    res = run_app("sample", "--out", tmp_path / "s", "--count", "1", "--frames", "100", "--variant", "static4")
    assert res.returncode == 0, res.stderr
    with h5py.File(tmp_path / "s" / "episode_0.hdf5", "r") as f:
        assert "cam_low" in f["/observations/images"] and "/base_action" not in f
    bad = run_app("sample", "--out", tmp_path / "t", "--variant", "nope")
    assert bad.returncode != 0
    assert_one_line_error(bad.stderr, "unknown variant 'nope'")
    raw = run_app("sample", "--out", tmp_path / "u", "--variant", "truncated", "--raw")
    assert_one_line_error(raw.stderr, "variant truncated stores compressed images")


def test_rules_needing_an_absent_signal_fail_on_that_episode(tmp_path: Path) -> None:
    s = generate(tmp_path / "src", count=1, task="shrimp", frames=150, variant="no_effort", workers=1)
    assert not convert_path(s.root, tmp_path / "out", task="shrimp").failed
    ep = tmp_path / "out" / "shrimp" / "episode_0.mcap"
    res = run_app("annotate", ep, "--rules", RULES / "shrimp.toml")
    assert res.returncode != 0
    assert_one_line_error(res.stderr, "episode_0.mcap", "no joint effort", "right_gripper.effort")
    assert EpisodeReader(ep).segment is None
