"""Write one episode as MCAP following mcaptools.contract.

Layout: uncompressed chunks (JPEG does not compress; zstd only costs CPU), one
topic per chunk (each `write_*` call ends its chunk), so a reader of the signal
topics never touches image chunks. Chunk and data-section CRCs are written.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import BinaryIO

import numpy as np
import xxhash
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from google.protobuf.timestamp_pb2 import Timestamp

from mcaptools import __version__, contract
from mcaptools.contract import EpisodeInfo, Signals
from mcaptools.episode.jointstates import encode_joints, varint
from mcaptools.episode.odometry import encode_base
from mcaptools.episode.records import RecordWriter
from mcaptools.episode.schemas import protobuf_schema

LIBRARY = f"mcapprog {__version__}"


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _timestamp_field(ns: int) -> bytes:
    """Field 1 (timestamp) of CompressedImage / JointStates, wire-encoded."""
    ts = _stamp(ns).SerializeToString()
    return b"\x0a" + varint(len(ts)) + ts


def _image_prefix(ns: int, camera: str, jpeg_len: int) -> bytes:
    """A foxglove.CompressedImage without its data, followed by the data field's tag and length.

    Protobuf fields may come in any order, so prefix + JPEG bytes is a complete
    message and the JPEG goes to the file without being copied into a buffer.
    """
    head = CompressedImage(timestamp=_stamp(ns), frame_id=camera, format="jpeg").SerializeToString()
    return head + b"\x12" + varint(jpeg_len)


class ImageDigest:
    """xxh3-128 over the per-camera xxh3-128 digests of every JPEG, cameras in contract order.

    A content key for caches, not a security hash (xxh3 runs ~10 GB/s; blake2b
    was 15% of a conversion).
    """

    def __init__(self, cameras: Sequence[str]) -> None:
        self._per_camera = {c: xxhash.xxh3_128() for c in cameras}

    def update(self, camera: str, data: bytes | memoryview) -> None:
        self._per_camera[camera].update(data)

    def hexdigest(self) -> str:
        total = xxhash.xxh3_128()
        for h in self._per_camera.values():
            total.update(h.digest())
        return total.hexdigest()


class EpisodeWriter:
    """Streams one episode: images in per-camera blocks, then signals, then the metadata record."""

    def __init__(self, stream: BinaryIO, start_time_ns: int, cameras: Sequence[str]) -> None:
        self.start_time_ns = start_time_ns
        self.cameras = tuple(cameras)
        self.digest = ImageDigest(self.cameras)
        self.bytes_images = 0
        self._w = RecordWriter(stream)
        self._w.start(library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._next_frame = {c: 0 for c in self.cameras}

    def _channel(self, topic: str, message_cls: type) -> int:
        if topic not in self._channels:
            name, data = protobuf_schema(message_cls)
            sid = self._w.add_schema(name, "protobuf", data)
            self._channels[topic] = self._w.add_channel(topic, "protobuf", sid)
        return self._channels[topic]

    def write_images(self, camera: str, jpegs: Sequence[bytes | memoryview]) -> None:
        """Append the next frames of one camera (JPEG bytes, written as given) as one chunk."""
        channel = self._channel(contract.image_topic(camera), CompressedImage)
        frame = self._next_frame[camera]
        messages: list[tuple[int, int, tuple[bytes, bytes | memoryview]]] = []
        for data in jpegs:
            t = contract.frame_log_time(self.start_time_ns, frame)
            messages.append((t, frame, (_image_prefix(t, camera, len(data)), data)))
            self.digest.update(camera, data)
            self.bytes_images += len(data)
            frame += 1
        self._next_frame[camera] = frame
        self._w.write_chunk(channel, messages)

    def _signal_chunk(self, topic: str, message_cls: type, rows: np.ndarray) -> None:
        """One chunk of per-frame messages: each frame's timestamp field, then its encoded row."""
        channel = self._channel(topic, message_cls)
        messages = []
        for t_idx in range(len(rows)):
            t = contract.frame_log_time(self.start_time_ns, t_idx)
            messages.append((t, t_idx, (_timestamp_field(t), rows[t_idx].tobytes())))
        self._w.write_chunk(channel, messages)

    def _joint_states(
        self, topic: str, position: np.ndarray, velocity: np.ndarray | None, effort: np.ndarray | None
    ) -> None:
        given = {"position": position, "velocity": velocity, "effort": effort}
        names = tuple(k for k, v in given.items() if v is not None)
        self._signal_chunk(topic, JointStates, encode_joints([given[k] for k in names], names))

    def write_signals(self, signals: Signals) -> None:
        """Joint states, action and (if present) base velocity, each topic its own chunk."""
        self._joint_states(
            contract.JOINT_STATES_TOPIC, signals.position, signals.velocity, signals.effort
        )
        self._joint_states(contract.ACTION_TOPIC, signals.action, None, None)
        if signals.base is not None:
            self._signal_chunk(contract.BASE_TOPIC, Odometry, encode_base(signals.base))

    def finish(self, info: EpisodeInfo) -> None:
        """Write the episode Metadata record and the summary. `info.image_digest` is filled in here."""
        info = dataclasses.replace(info, image_digest=self.digest.hexdigest())
        self._w.add_metadata(contract.EPISODE_METADATA, info.to_metadata())
        self._w.finish()
