"""The episode writer and reader, checked against the plain `mcap` readers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from episode_factory import START_NS, make_episode
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from mcap.reader import NonSeekingReader, make_reader

from mcaptools import contract
from mcaptools.episode.reader import EpisodeReader
from mcaptools.errors import EpisodeError


@pytest.fixture
def episode(tmp_path: Path):
    path = tmp_path / "episode_0.mcap"
    jpegs, signals = make_episode(path, frames=120)
    return path, jpegs, signals


def test_plain_mcap_reader_with_crc_validation(episode) -> None:
    path, jpegs, signals = episode
    with open(path, "rb") as f:  # validates every chunk CRC and the data-section CRC
        msgs = list(NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert len(msgs) == 120 * 7  # 3 cameras, joints, action, base, /tf
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            k = message.sequence
            assert message.log_time == START_NS + k * contract.FRAME_NS
            cam = contract.camera_of_topic(channel.topic)
            if cam:
                img = CompressedImage.FromString(message.data)
                assert img.data == jpegs[cam][k] and img.format == "jpeg" and img.frame_id == cam
                assert schema.name == "foxglove.CompressedImage" and schema.encoding == "protobuf"
            elif channel.topic == contract.JOINT_STATES_TOPIC:
                # byte-identical to protobuf's own serialisation of the same message
                js = JointStates.FromString(message.data)
                ref = JointStates(
                    timestamp=js.timestamp,
                    joints=[
                        JointState(
                            name=n,
                            position=float(signals.position[k, i]),
                            velocity=float(signals.velocity[k, i]),
                            effort=float(signals.effort[k, i]),
                        )
                        for i, n in enumerate(contract.JOINT_NAMES)
                    ],
                )
                assert ref.SerializeToString() == message.data
                assert js.timestamp.ToNanoseconds() == message.log_time
            elif channel.topic == contract.BASE_TOPIC:
                odo = Odometry.FromString(message.data)
                assert odo.linear_velocity.x == pytest.approx(float(signals.base[k, 0]))
        assert summary.statistics.message_count == 840
        assert {c.topic for c in summary.channels.values()} == {
            *(contract.image_topic(c) for c in contract.CAMERAS),
            *contract.SIGNAL_TOPICS,
        }


def test_one_topic_per_chunk_and_uncompressed(episode) -> None:
    path, _, _ = episode
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    for ci in summary.chunk_indexes:
        assert len(ci.message_index_offsets) == 1
        assert ci.compression == ""


def test_reader_signals_frames_and_metadata(episode) -> None:
    path, jpegs, signals = episode
    r = EpisodeReader(path)
    s = r.signals()
    for name in ("position", "velocity", "effort", "action", "base"):
        np.testing.assert_array_equal(getattr(s, name), getattr(signals, name))
    for cam in contract.CAMERAS:
        for k in (0, 49, 50, 119, 73):
            assert r.jpeg(cam, k) == jpegs[cam][k]
    assert r.info.frame_count == 120 and r.info.task == "cabinet"
    assert r.segment is None
    with pytest.raises(EpisodeError, match="frame 120 out of range"):
        r.jpeg("cam_high", 120)
    with pytest.raises(EpisodeError, match="no camera 'cam_low'"):
        r.jpeg("cam_low", 0)


def test_signal_read_touches_only_signal_chunks(episode) -> None:
    path, _, _ = episode
    r = EpisodeReader(path)
    r.signals()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    image_chunks = [
        ci
        for ci in summary.chunk_indexes
        if contract.camera_of_topic(summary.channels[next(iter(ci.message_index_offsets))].topic)
    ]
    image_bytes = sum(ci.uncompressed_size for ci in image_chunks)
    # tiny images here, so only 'no image chunk was read' is checked; the ratio on real-size
    # episodes is benchmarked (bench/bench_convert.py)
    assert 0 < r.bytes_read < image_bytes / 4


def test_reader_survives_pickling_for_workers(episode) -> None:
    import pickle

    path, jpegs, _ = episode
    r = EpisodeReader(path)
    r.jpeg("cam_high", 3)
    r2 = pickle.loads(pickle.dumps(r))
    assert r2.jpeg("cam_high", 7) == jpegs["cam_high"][7]


def test_metadata_record_is_plain_strings(episode) -> None:
    path, _, _ = episode
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    rec = meta[contract.EPISODE_METADATA]
    assert all(isinstance(v, str) for v in rec.values())
    assert json.loads(rec["joint_names"]) == list(contract.JOINT_NAMES)
    assert rec["color_order"] == "RGB"
    assert len(rec["image_digest"]) == 32


def test_not_an_episode(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(EpisodeError, match="not an MCAP file"):
        EpisodeReader(bad)
    path = tmp_path / "t.mcap"
    make_episode(path, frames=10)
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(EpisodeError, match="incomplete MCAP file"):
        EpisodeReader(trunc)
