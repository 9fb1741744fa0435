"""Raw-frame HDF5 and LeRobot v3.0 → MCAP: frames re-encoded once, signals exact, absences honest."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import NonSeekingReader, make_reader

from mcaptools import contract
from mcaptools.convert import DEFAULT_JPEG_QUALITY, convert_path
from mcaptools.episode.reader import EpisodeReader

# Mean absolute error (0–255 levels) of one JPEG encode at the default quality 90 on the
# sample scenes; measured ~0.5–1.5, bound with margin.
MAX_MEAN_ERROR = 3.0


def _decoded(path: Path, cam: str) -> list[np.ndarray]:
    with open(path, "rb") as f:
        return [
            cv2.imdecode(np.frombuffer(CompressedImage.FromString(m.data).data, np.uint8), cv2.IMREAD_UNCHANGED)
            for _, _, m in make_reader(f).iter_messages(topics=[contract.image_topic(cam)])
        ]


def test_raw_frames_within_jpeg_error(sample_raw, tmp_path: Path) -> None:
    batch = convert_path(sample_raw.root, tmp_path)
    assert not batch.failed, batch.failed
    path = tmp_path / "cabinet" / "episode_0.mcap"
    with h5py.File(sample_raw.root / "episode_0.hdf5", "r") as f:
        for cam in contract.CAMERAS:
            raw = f[f"/observations/images/{cam}"][()]
            dec = [d[..., ::-1] for d in _decoded(path, cam)]  # encoded as viewers expect: imdecode gives BGR
            assert len(dec) == len(raw)
            err = np.mean([np.abs(d.astype(np.int16) - r.astype(np.int16)).mean() for d, r in zip(dec, raw)])
            assert err < MAX_MEAN_ERROR, (cam, err)
            # true colours: the BGR array from cv2, reversed, is the recorded RGB (not its swap)
            assert np.abs(dec[5].astype(int) - raw[5].astype(int)).mean() < np.abs(
                dec[5][..., ::-1].astype(int) - raw[5].astype(int)
            ).mean() or np.allclose(raw[5], raw[5][..., ::-1])
    info = EpisodeReader(path).info
    assert info.source_format == "hdf5-raw" and info.jpeg_quality == str(DEFAULT_JPEG_QUALITY)
    assert info.color_order == "BGR" and info.color_tag == "none"


def test_raw_layouts_give_the_same_frames(sample_raw, tmp_path: Path) -> None:
    """One-frame chunks and contiguous rows (read through a memory map) and gzip-filtered chunks
    (read by h5py) encode to identical JPEGs."""
    layouts = {
        "contiguous": dict(chunks=None),
        "gzip": dict(chunks=(1, 480, 640, 3), compression="gzip", compression_opts=1),
    }
    with h5py.File(sample_raw.root / "episode_0.hdf5", "r") as a:
        for name, kw in layouts.items():
            dst = tmp_path / name / "cabinet" / "episode_0.hdf5"
            dst.parent.mkdir(parents=True)
            with h5py.File(dst, "w") as b:
                for key in (
                    "/observations/qpos",
                    "/observations/qvel",
                    "/observations/effort",
                    "/action",
                    "/base_action",
                ):
                    b.create_dataset(key, data=a[key][()])
                for cam in contract.CAMERAS:
                    b.create_dataset(f"/observations/images/{cam}", data=a[f"/observations/images/{cam}"][()], **kw)
    outs = {}
    for name, src in [
        ("chunked", sample_raw.root / "episode_0.hdf5"),
        *((n, tmp_path / n / "cabinet" / "episode_0.hdf5") for n in layouts),
    ]:
        batch = convert_path(src, tmp_path / f"out-{name}", task="cabinet")
        assert not batch.failed, batch.failed
        with open(tmp_path / f"out-{name}" / "cabinet" / "episode_0.mcap", "rb") as f:
            outs[name] = [
                CompressedImage.FromString(m.data).data
                for _, _, m in make_reader(f).iter_messages(topics=[contract.image_topic("cam_high")])
            ]
    assert outs["contiguous"] == outs["chunked"] == outs["gzip"]


def test_lerobot_roundtrip(sample_lerobot, tmp_path: Path) -> None:
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    batch = convert_path(sample_lerobot.root, tmp_path)  # task inferred from aloha_mobile_cabinet
    assert not batch.failed, batch.failed
    assert [r.status for r in batch.results] == ["converted", "converted"]
    ds = LeRobotDataset(sample_lerobot.repo_id or "x/y", root=sample_lerobot.root, video_backend="pyav")
    table = pq.read_table(next((sample_lerobot.root / "data").rglob("*.parquet"))).to_pandas()
    for ep in (0, 1):
        path = tmp_path / "cabinet" / f"episode_{ep}.mcap"
        r = EpisodeReader(path)
        assert r.info.source_format == "lerobot" and r.info.absent == ("base_velocity",)
        assert "joint_velocity" in r.info.derived
        assert contract.BASE_TOPIC not in r.topics
        s = r.signals()
        assert s.base is None
        rows = table[table["episode_index"] == ep].sort_values("frame_index")
        np.testing.assert_array_equal(s.position, np.stack(rows["observation.state"].to_numpy()).astype(np.float32))
        np.testing.assert_array_equal(s.action, np.stack(rows["action"].to_numpy()).astype(np.float32))
        np.testing.assert_array_equal(s.effort, np.stack(rows["observation.effort"].to_numpy()).astype(np.float32))
        expected_vel = np.gradient(s.position.astype(np.float64), 1 / 50, axis=0).astype(np.float32)
        np.testing.assert_allclose(s.velocity, expected_vel, rtol=0, atol=1e-5)
        # frames: what lerobot's own loader decodes for the same index, within one JPEG encode
        first = int(rows["index"].iloc[0])
        for k in (0, 7, r.frame_count - 1):
            item = ds[first + k]
            for cam in contract.CAMERAS:
                ref = (item[f"observation.images.{cam}"].permute(1, 2, 0).numpy() * 255).round().astype(np.int16)
                got = cv2.imdecode(np.frombuffer(r.jpeg(cam, k), np.uint8), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(
                    np.int16
                )
                assert np.abs(got - ref).mean() < MAX_MEAN_ERROR, (ep, k, cam)
        with open(path, "rb") as f:
            assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == 5 * r.frame_count
