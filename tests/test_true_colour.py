"""True colours in viewers for every source, while the model reads the same pixel arrays.

Recorded JPEGs keep their image data and gain an ICC profile that swaps red and blue: a
colour-managed decoder (LittleCMS here, Chromium in Foxglove) shows the scene's colours, and
libjpeg (cv2, the model's decoder) returns the arrays it returned before. Raw and LeRobot frames
are encoded as viewers expect. The feature-cache key knows the channel order.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import h5py
import numpy as np
from PIL import Image, ImageCms

from mcaptools import contract
from mcaptools.convert import convert_path
from mcaptools.episode.colour import ICC_SWAP_TAG, untag
from mcaptools.episode.reader import EpisodeReader
from progress_model.cache import Extractor
from progress_model.dataset import decode_flag, decode_frame

SIZE = 64


def _viewer(jpeg: bytes) -> np.ndarray:
    """What a colour-managed viewer shows: the JPEG decoded, then its ICC profile applied (sRGB out)."""
    img = Image.open(io.BytesIO(jpeg))
    icc = img.info.get("icc_profile")
    if icc:
        img = ImageCms.profileToProfile(img, ImageCms.ImageCmsProfile(io.BytesIO(icc)), ImageCms.createProfile("sRGB"))
    return np.asarray(img.convert("RGB"), np.int16)


def _model(reader: EpisodeReader, cam: str, k: int) -> np.ndarray:
    """What the progress model's dataset decodes for this frame (its decode with the file's order)."""
    return decode_frame(reader.jpeg(cam, k), SIZE, decode_flag((480, 640), SIZE), reader.info.color_order)


def _channel_metadata(reader: EpisodeReader, topic: str) -> dict[str, str]:
    return next(dict(c.metadata) for c in reader.summary.channels.values() if c.topic == topic)


def test_recorded_jpegs_true_in_viewers_same_arrays_for_the_model(sample_hdf5, converted_hdf5: Path) -> None:
    reader = EpisodeReader(converted_hdf5 / "episode_0.mcap")
    assert (reader.info.color_order, reader.info.color_tag) == ("RGB", ICC_SWAP_TAG)
    with h5py.File(sample_hdf5.root / "episode_0.hdf5", "r") as f:
        lens = f["/compress_len"][()].astype(int)
        for i, cam in enumerate(contract.CAMERAS):
            meta = _channel_metadata(reader, contract.image_topic(cam))
            assert meta == {"color_order": "RGB", "color_tag": ICC_SWAP_TAG}
            for k in (0, 77, 149):
                recorded = f[f"/observations/images/{cam}"][k, : lens[i, k]].tobytes()
                stored = reader.jpeg(cam, k)
                assert untag(stored) == recorded
                # the model: bit-identical arrays to decoding the recording itself
                ref = decode_frame(recorded, SIZE, decode_flag((480, 640), SIZE), "RGB")
                np.testing.assert_array_equal(_model(reader, cam, k), ref)
                # the viewer: the scene's colours (the recorder's RGB arrays = cv2.imdecode of the
                # recording), not the red/blue swap a viewer shows for the untagged recording
                scene = cv2.imdecode(np.frombuffer(recorded, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
                assert np.abs(_viewer(stored) - scene).mean() < 2.0
                assert np.abs(_viewer(recorded) - scene).mean() > 10 * np.abs(_viewer(stored) - scene).mean()


def _check_reencoded(reader: EpisodeReader, frames: dict[str, np.ndarray], ks: list[int]) -> None:
    """Re-encoded frames: viewers and the model both see the source's RGB frames (within JPEG error)."""
    assert (reader.info.color_order, reader.info.color_tag) == ("BGR", "none")
    for cam, rgb in frames.items():
        assert _channel_metadata(reader, contract.image_topic(cam)) == {"color_order": "BGR", "color_tag": "none"}
        for j, k in enumerate(ks):
            src = rgb[j].astype(np.int16)
            view = _viewer(reader.jpeg(cam, k))
            assert np.abs(view - src).mean() < 3.0
            assert np.abs(view - src[..., ::-1]).mean() > 3 * np.abs(view - src).mean() + 1
            small = cv2.resize(rgb[j], (SIZE, SIZE), interpolation=cv2.INTER_AREA).astype(np.int16)
            assert np.abs(_model(reader, cam, k).astype(np.int16) - small).mean() < 3.0


def test_raw_frames_true_colours(sample_raw, tmp_path: Path) -> None:
    batch = convert_path(sample_raw.root, tmp_path, episodes={0})
    assert not batch.failed, batch.failed
    ks = [0, 50, 99]
    with h5py.File(sample_raw.root / "episode_0.hdf5", "r") as f:
        frames = {c: f[f"/observations/images/{c}"][ks] for c in contract.CAMERAS}
    _check_reencoded(EpisodeReader(tmp_path / "cabinet" / "episode_0.mcap"), frames, ks)


def test_lerobot_frames_true_colours(sample_lerobot, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    batch = convert_path(sample_lerobot.root, tmp_path, episodes={1})
    assert not batch.failed, batch.failed
    ds = LeRobotDataset(sample_lerobot.repo_id or "x/y", root=sample_lerobot.root, video_backend="pyav")
    first = int(ds.meta.episodes[1]["dataset_from_index"])
    ks = [0, 60]
    frames = {
        c: np.stack(
            [
                (ds[first + k][f"observation.images.{c}"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                for k in ks
            ]
        )
        for c in contract.CAMERAS
    }
    _check_reencoded(EpisodeReader(tmp_path / "cabinet" / "episode_1.mcap"), frames, ks)


def test_feature_cache_key_has_channel_order_and_decode_version() -> None:
    ext = Extractor("mobilenet_v2", "w", 224, (1, 2, 3), "fp32", 17920)
    assert ext.key("d", "cam_high", "RGB") != ext.key("d", "cam_high", "BGR")
    assert ext.key("d", "cam_high", "rgb") == ext.key("d", "cam_high")
