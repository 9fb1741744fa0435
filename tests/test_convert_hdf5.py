"""Compressed HDF5 → MCAP round trip, checked with h5py and the plain mcap reader."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
from conftest import run_app, run_cli
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from mcap.reader import NonSeekingReader, make_reader

from mcaptools import __version__, contract
from mcaptools.convert import convert_path
from mcaptools.episode.colour import untag


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            out.setdefault(channel.topic, []).append(message)
    return out


def test_jpeg_bytes_identical_and_signals_equal(sample_hdf5, converted_hdf5: Path) -> None:
    for ep in sample_hdf5.episodes:
        src = sample_hdf5.root / ep.file
        mcap_path = converted_hdf5 / f"episode_{ep.index}.mcap"
        msgs = _messages(mcap_path)
        with h5py.File(src, "r") as f:
            lens = f["/compress_len"][()].astype(int)
            for i, cam in enumerate(contract.CAMERAS):
                rows = f[f"/observations/images/{cam}"][()]
                got = [CompressedImage.FromString(m.data).data for m in msgs[contract.image_topic(cam)]]
                assert len(got) == ep.frames
                for k in range(ep.frames):
                    # the recorded bytes, plus one ICC marker segment for viewers (episode/colour.py)
                    assert untag(got[k]) == rows[k, : lens[i, k]].tobytes() != got[k]
            js = [JointStates.FromString(m.data) for m in msgs[contract.JOINT_STATES_TOPIC]]
            for field, name in (("position", "qpos"), ("velocity", "qvel"), ("effort", "effort")):
                arr = np.array([[getattr(j, field) for j in s.joints] for s in js], np.float32)
                np.testing.assert_array_equal(arr, f[f"/observations/{name}"][()])
            assert [j.name for j in js[0].joints] == list(contract.JOINT_NAMES)
            act = np.array(
                [[j.position for j in JointStates.FromString(m.data).joints] for m in msgs[contract.ACTION_TOPIC]],
                np.float32,
            )
            np.testing.assert_array_equal(act, f["/action"][()])
            base = np.array(
                [
                    [o.linear_velocity.x, o.angular_velocity.z]
                    for o in (Odometry.FromString(m.data) for m in msgs[contract.BASE_TOPIC])
                ],
                np.float32,
            )
            np.testing.assert_array_equal(base, f["/base_action"][()])


def test_clock_metadata_and_crcs(sample_hdf5, converted_hdf5: Path) -> None:
    ep = sample_hdf5.episodes[0]
    path = converted_hdf5 / "episode_0.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}[contract.EPISODE_METADATA]
    start = int(meta["start_time_ns"])
    src = sample_hdf5.root / ep.file
    assert start == (os.stat(src).st_mtime_ns - ep.frames * contract.FRAME_NS) // 1_000_000 * 1_000_000
    assert start > 978_307_200 * 10**9  # never near 0
    for topic, msgs in _messages(path).items():
        assert [m.log_time for m in msgs] == [start + k * 20_000_000 for k in range(ep.frames)], topic
    assert meta["task"] == "cabinet" and meta["source_format"] == "hdf5"
    assert meta["converter_version"] == __version__ and meta["jpeg_quality"] == "passthrough"
    assert int(meta["frame_count"]) == ep.frames and int(meta["source_episode"]) == 0
    assert json.loads(meta["cameras"]) == list(contract.CAMERAS) and json.loads(meta["absent"]) == []
    assert meta["source_path"] == str(src.resolve())
    with open(path, "rb") as f:  # chunk CRCs and the data-section CRC
        assert (
            sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == 7 * ep.frames
        )  # 3 cameras, joints, action, base, /tf


def test_rerun_skips_overwrite_and_changed_source_reconvert(sample_hdf5, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = convert_path(sample_hdf5.root, out, episodes={0, 1})
    assert [r.status for r in first.results] == ["converted", "converted"]
    mtime = (out / "cabinet" / "episode_0.mcap").stat().st_mtime_ns
    again = convert_path(sample_hdf5.root, out, episodes={0, 1})
    assert [r.status for r in again.results] == ["skipped", "skipped"]
    assert (out / "cabinet" / "episode_0.mcap").stat().st_mtime_ns == mtime
    res = run_app("convert", sample_hdf5.root, "--out", out, "--episodes", "0", "--overwrite")
    assert res.returncode == 0, res.stderr
    assert "1 converted" in res.stdout
    # a copy of the source with another mtime is another fingerprint: converted again
    src = tmp_path / "src" / "cabinet"
    src.mkdir(parents=True)
    data = (sample_hdf5.root / "episode_1.hdf5").read_bytes()
    (src / "episode_1.hdf5").write_bytes(data)
    os.utime(src / "episode_1.hdf5", ns=(10**18, 10**18))
    r = convert_path(src, out, episodes={1})
    assert r.results[0].status == "converted"


def test_workers_give_identical_files(sample_hdf5, converted_hdf5: Path, tmp_path: Path) -> None:
    res = run_cli("convert", sample_hdf5.root, "--out", tmp_path, "--workers", "2")
    assert res.returncode == 0, res.stderr
    assert "3 converted, 0 skipped, 0 failed" in res.stdout
    for k in range(3):
        assert (tmp_path / "cabinet" / f"episode_{k}.mcap").read_bytes() == (
            converted_hdf5 / f"episode_{k}.mcap"
        ).read_bytes()


def test_single_file_task_option_and_episode_selection(sample_hdf5, tmp_path: Path) -> None:
    res = run_app(
        "convert",
        sample_hdf5.root / "episode_1.hdf5",
        "--out",
        tmp_path,
        "--task",
        "my_task",
        "--start-time",
        "2024-05-01T12:00:00+00:00",
    )
    assert res.returncode == 0, res.stderr
    out = tmp_path / "my_task" / "episode_1.mcap"
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}[contract.EPISODE_METADATA]
    assert meta["task"] == "my_task" and int(meta["start_time_ns"]) == 1714564800 * 10**9
    res = run_app("convert", sample_hdf5.root, "--out", tmp_path / "sel", "--episodes", "0,2")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "sel" / "cabinet").iterdir()) == ["episode_0.mcap", "episode_2.mcap"]


def test_inspect_table_and_json(converted_hdf5: Path) -> None:
    res = run_app("inspect", converted_hdf5 / "episode_0.mcap", "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    topics = {t["topic"]: t for t in d["topics"]}
    assert topics["/cameras/cam_high/image"]["schema"] == "foxglove.CompressedImage"
    assert topics["/joint_states"]["messages"] == 150
    assert d["annotation"]["annotated"] is False and d["absent"] == [] and d["duration_s"] == 2.98
    res = run_app("inspect", converted_hdf5)
    assert res.returncode == 0 and "foxglove.JointStates" in res.stdout and "annotated: no" in res.stdout


def test_float64_arrays_and_filtered_image_rows(sample_hdf5, tmp_path: Path) -> None:
    """Released files with float64 signals and gzip-chunked rows go through h5py's own reads."""
    src = tmp_path / "src" / "cabinet"
    src.mkdir(parents=True)
    dst = src / "episode_0.hdf5"
    with h5py.File(sample_hdf5.root / "episode_0.hdf5", "r") as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v
        for name in ("/observations/qpos", "/observations/qvel", "/observations/effort", "/action", "/base_action"):
            b.create_dataset(name, data=a[name][()].astype(np.float64))
        b.create_dataset("/compress_len", data=a["/compress_len"][()])
        for cam in contract.CAMERAS:
            rows = a[f"/observations/images/{cam}"][()]
            b.create_dataset(f"/observations/images/{cam}", data=rows, chunks=(8, rows.shape[1]), compression="gzip")
    batch = convert_path(src, tmp_path / "out")
    assert not batch.failed, batch.failed
    msgs = _messages(tmp_path / "out" / "cabinet" / "episode_0.mcap")
    with h5py.File(dst, "r") as f:
        lens = f["/compress_len"][()].astype(int)
        rows = f["/observations/images/cam_left_wrist"][()]
        got = [CompressedImage.FromString(m.data).data for m in msgs[contract.image_topic("cam_left_wrist")]]
        assert [untag(g) for g in got] == [rows[k, : lens[1, k]].tobytes() for k in range(len(rows))]
        js = [JointStates.FromString(m.data) for m in msgs[contract.JOINT_STATES_TOPIC]]
        qpos = np.array([[j.position for j in s.joints] for s in js], np.float32)
        np.testing.assert_array_equal(qpos, f["/observations/qpos"][()].astype(np.float32))


def test_worker_pool_after_torch_and_cv2_threads(sample_hdf5, tmp_path: Path) -> None:
    """A caller that already ran torch and cv2 thread pools gets forkserver workers, not a hang."""
    import signal

    import cv2
    import torch

    torch.set_num_threads(2)
    (torch.randn(256, 256) @ torch.randn(256, 256)).sum().item()
    cv2.resize(np.zeros((480, 640, 3), np.uint8), (224, 224))
    signal.alarm(120)  # a deadlocked pool fails the test instead of hanging the suite
    try:
        batch = convert_path(sample_hdf5.root, tmp_path, workers=2)
    finally:
        signal.alarm(0)
    assert [r.status for r in batch.results] == ["converted"] * 3
