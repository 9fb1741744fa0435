"""The dataset reads annotated MCAP episodes directly: labels, cameras, decoding, sampling, splits."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mcaptools import contract
from mcaptools.contract import EpisodeInfo, Segment, Signals
from mcaptools.episode.reader import EpisodeReader
from mcaptools.episode.writer import EpisodeWriter
from mcaptools.errors import EpisodeError
from progress_model.dataset import (
    FrameDataset,
    Sampling,
    SequenceDataset,
    decode_flag,
    decode_frame,
    find_episodes,
    frame_loader,
    load_split,
    make_split,
    normalize,
    sample_indices,
)
from progress_model.errors import ModelError

CAMS = list(contract.CAMERAS)


def write_episode(
    path: Path, cameras: tuple[str, ...], frames: int = 40, segment: tuple[int, int] | None = (5, 30)
) -> Path:
    """A small real episode through the project's writer (and annotation writer)."""
    from mcaptools.annotate import write_annotation

    t0 = 1_700_000_000_000_000_000
    with open(path, "wb") as f:
        w = EpisodeWriter(f, t0, cameras)
        for cam in cameras:
            imgs = [np.full((48, 64, 3), (k * 5) % 255, np.uint8) for k in range(frames)]
            w.write_images(cam, [cv2.imencode(".jpg", im)[1].tobytes() for im in imgs])
        z = np.zeros((frames, contract.N_JOINTS), np.float32)
        w.write_signals(Signals(z, z, z, z, None))
        w.finish(
            EpisodeInfo(
                task="cabinet",
                source_path=str(path),
                source_format="hdf5",
                source_fingerprint="t",
                source_episode=0,
                frame_count=frames,
                start_time_ns=t0,
                image_digest="",
                converter_version="test",
                cameras=cameras,
                image_size=(48, 64),
                absent=("base_velocity",),
            )
        )
    if segment is not None:
        write_annotation(path, Segment(segment[0], segment[1], "test", "test"), frames, {"rules": "test"})
    return path


def test_finds_annotated_episodes_with_their_segments(sample: list[Path]) -> None:
    refs = find_episodes(sample[0].parent, CAMS)
    assert [r.path for r in refs] == [str(p) for p in sample]
    lengths = []
    for ref, path in zip(refs, sample):
        with EpisodeReader(path) as r:
            seg = r.segment
            assert seg is not None
            assert (ref.start, ref.end, ref.frame_count, ref.task) == (
                seg.start_frame,
                seg.end_frame,
                r.info.frame_count,
                "cabinet",
            )
        y = ref.labels(ref.frames)
        assert y[0] == 0.0 and y[-1] == 1.0 and np.all(np.diff(y) > 0)
        lengths.append(ref.length)
    assert max(lengths) >= 1.3 * min(lengths)  # action lengths vary: counting frames cannot work


def test_camera_subsets_and_missing_cameras(tmp_path: Path, sample: list[Path]) -> None:
    ds = FrameDataset(find_episodes(sample[:1], ["cam_left_wrist"]), ["cam_left_wrist"], 64, [(0, 100)])
    assert ds[0].shape == (1, 3, 64, 64) and ds[0].dtype == torch.uint8
    only_high = write_episode(tmp_path / "high_only.mcap", ("cam_high",))
    assert len(find_episodes([only_high], ["cam_high"])) == 1
    with pytest.raises(ModelError) as e:
        find_episodes([sample[0], only_high], ["cam_high", "cam_left_wrist"])
    assert str(e.value) == f"{only_high}: has cameras cam_high; lacks requested cam_left_wrist"


def test_no_annotated_episode_is_an_error(tmp_path: Path) -> None:
    folder = tmp_path / "raw"
    folder.mkdir()
    write_episode(folder / "a.mcap", ("cam_high",), segment=None)
    write_episode(folder / "b.mcap", ("cam_high",), segment=None)
    with pytest.raises(ModelError) as e:
        find_episodes(folder, ["cam_high"])
    assert str(e.value) == f"{folder}: no annotated episodes among 2 .mcap files (run annotate first)"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelError, match="no .mcap episodes found"):
        find_episodes(empty, ["cam_high"])
    (tmp_path / "bad.mcap").write_bytes(b"junk")
    with pytest.raises(EpisodeError, match="bad.mcap: not an MCAP file"):  # the reader's error, as it is
        find_episodes([tmp_path / "bad.mcap"], ["cam_high"])


def test_decode_reduces_when_it_can_and_keeps_rgb() -> None:
    assert decode_flag((480, 640), 224) == cv2.IMREAD_REDUCED_COLOR_2
    assert decode_flag((480, 640), 64) == cv2.IMREAD_REDUCED_COLOR_4
    assert decode_flag((480, 640), 60) == cv2.IMREAD_REDUCED_COLOR_8
    assert decode_flag((480, 640), 256) == cv2.IMREAD_COLOR
    img = np.zeros((480, 640, 3), np.uint8)
    img[..., 0] = 250  # channel 0 = red in the RGB arrays the recorder hands to cv2
    data = cv2.imencode(".jpg", img)[1].tobytes()
    rgb = decode_frame(data, 64, decode_flag((480, 640), 64), "RGB")
    assert rgb.shape == (64, 64, 3) and rgb[..., 0].mean() > 200 and rgb[..., 2].mean() < 30
    bgr_file = decode_frame(data, 64, cv2.IMREAD_COLOR, "BGR")  # a file whose arrays went in as BGR
    assert bgr_file[..., 2].mean() > 200
    full = cv2.resize(
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), (64, 64), interpolation=cv2.INTER_AREA
    )
    assert np.abs(rgb.astype(int) - full.astype(int)).max() <= 3
    x = normalize(torch.from_numpy(rgb).permute(2, 0, 1))
    assert x.dtype == torch.float32 and abs(float(x[0].mean()) - (250 / 255 - 0.485) / 0.229) < 0.1


def test_loader_workers_read_the_same_frames(sample: list[Path]) -> None:
    refs = find_episodes(sample[:2], CAMS)
    items = [(i, int(k)) for i, r in enumerate(refs) for k in r.frames[::40]]
    ds = FrameDataset(refs, CAMS, 64, items)
    serial = torch.cat(list(frame_loader(ds, batch_size=4)))
    # the parent has run cv2 and torch on several threads: a plain fork could now deadlock
    cv2.setNumThreads(2)
    cv2.resize(np.zeros((2000, 2000, 3), np.uint8), (999, 999), interpolation=cv2.INTER_AREA)
    torch.randn(512, 512) @ torch.randn(512, 512)
    forked = torch.cat(list(frame_loader(ds, batch_size=4, num_workers=2, timeout=120)))
    assert torch.equal(ds[len(items) - 1], serial[-1])  # single items and batches agree
    assert serial.shape == (len(items), 3, 3, 64, 64)
    assert torch.equal(serial, forked)
    # and the frames are the episode's own: frame k of cam c decoded directly
    with EpisodeReader(refs[1].path) as r:
        k = items[-1][1]
        direct = decode_frame(r.jpeg("cam_right_wrist", k), 64, cv2.IMREAD_REDUCED_COLOR_4)
    assert torch.equal(serial[-1, 2], torch.from_numpy(direct).permute(2, 0, 1))


def test_sequences_are_packed_with_padded_labels(sample: list[Path]) -> None:
    refs = find_episodes(sample[:2], ["cam_high"])
    items = [(0, refs[0].frames[:7]), (1, refs[1].frames[10:14])]
    ds = SequenceDataset(refs, ["cam_high"], 32, items)
    batch = next(iter(frame_loader(ds, batch_size=2, num_workers=1)))
    assert batch["frames"].shape == (11, 1, 3, 32, 32)  # packed: 7 + 4 frames, no padding
    assert batch["lengths"].tolist() == [7, 4] and batch["mask"].sum(1).tolist() == [7, 4]
    assert torch.allclose(batch["progress"][1, :4], torch.from_numpy(refs[1].labels(refs[1].frames[10:14])))
    single = FrameDataset(refs, ["cam_high"], 32, [(1, int(refs[1].frames[12]))])[0]
    assert torch.equal(batch["frames"][7 + 2], single)


def test_sampling_whole_segments_and_variable_frame_rate(sample: list[Path]) -> None:
    ref = find_episodes(sample[:1], ["cam_high"])[0]
    rng = np.random.default_rng(0)
    whole = sample_indices(rng, ref, Sampling(segments=False, vfr=False))
    assert whole.tolist() == ref.frames.tolist()
    seg_lengths, strides = set(), set()
    for _ in range(200):
        seg = sample_indices(rng, ref, Sampling(segments=True, segment_prob=1.0, vfr=False))
        assert ref.start <= seg[0] and seg[-1] <= ref.end and np.all(np.diff(seg) == 1)
        assert len(seg) >= 16
        seg_lengths.add(len(seg))
        vfr = sample_indices(rng, ref, Sampling(segments=False, vfr=True, vfr_max_stride=5))
        assert vfr[0] == ref.start and np.all(np.diff(vfr) >= 1) and np.all(np.diff(vfr) <= 5 + 4)
        strides |= set(np.diff(vfr).tolist())
    assert len(seg_lengths) > 50  # random lengths
    assert {1, 2, 3, 4, 5} <= strides  # each part at its own stride
    labels = ref.labels(seg)
    assert labels[0] == pytest.approx((seg[0] - ref.start) / (ref.end - ref.start))  # labels of the whole video
    a = sample_indices(np.random.default_rng(7), ref, Sampling())
    b = sample_indices(np.random.default_rng(7), ref, Sampling())
    assert a.tolist() == b.tolist()
    capped = sample_indices(rng, ref, Sampling(segments=False, vfr=False, max_len=20))
    assert len(capped) == 20


def test_split_by_episode_is_seeded_and_checkable(tmp_path: Path, sample: list[Path]) -> None:
    refs = find_episodes(sample, ["cam_high"])
    s1 = make_split(refs, 0, 0.15, 0.2)
    assert make_split(refs, 0, 0.15, 0.2) == s1 and make_split(refs, 1, 0.15, 0.2) != s1
    parts = s1["train"] + s1["val"] + s1["test"]
    assert sorted(parts) == sorted(r.path for r in refs) and len(set(parts)) == len(parts)
    assert len(s1["test"]) == 2 and len(s1["val"]) == 2
    path = tmp_path / "split.json"
    path.write_text(json.dumps(s1))
    assert load_split(path, refs)["test"] == s1["test"]
    path.write_text(json.dumps({"train": ["/elsewhere/x.mcap"]}))
    with pytest.raises(ModelError, match="train episode /elsewhere/x.mcap is not among the annotated episodes"):
        load_split(path, refs)
