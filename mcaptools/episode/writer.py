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
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from google.protobuf.timestamp_pb2 import Timestamp

from mcaptools import __version__, contract
from mcaptools.contract import EpisodeInfo, Signals
from mcaptools.episode.colour import ICC_SWAP_TAG, icc_segment, tag_offset
from mcaptools.episode.jointstates import encode_joints, varint
from mcaptools.episode.odometry import encode_odometry, encode_transforms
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


def _signal_metadata(*keys: str) -> dict[str, str]:
    """A signal channel's metadata: the unit of each field, as recorded (see contract.UNITS)."""
    return {f"unit.{k}": contract.UNITS[k] for k in keys}


class EpisodeWriter:
    """Streams one episode: images in per-camera blocks, then signals, then the metadata record.

    `color_order`: what cv2.imdecode returns for the JPEGs given (docs/contract.md, Images);
    `icc_tag`: insert the red/blue-swapping ICC profile into each JPEG (recorded RGB-as-BGR JPEGs
    then show true colours in colour-managed viewers; see episode/colour.py).
    """

    def __init__(
        self,
        stream: BinaryIO,
        start_time_ns: int,
        cameras: Sequence[str],
        *,
        color_order: str = "RGB",
        icc_tag: bool = False,
    ) -> None:
        self.start_time_ns = start_time_ns
        self.cameras = tuple(cameras)
        self.color_order = color_order
        self.icc_tag = icc_tag
        self._tagged = False  # set once any JPEG was tagged
        self.digest = ImageDigest(self.cameras)
        self._w = RecordWriter(stream)
        self._w.start(library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._next_frame = {c: 0 for c in self.cameras}

    def _channel(self, topic: str, message_cls: type, metadata: dict[str, str] | None = None) -> int:
        if topic not in self._channels:
            name, data = protobuf_schema(message_cls)
            sid = self._w.add_schema(name, "protobuf", data)
            self._channels[topic] = self._w.add_channel(topic, "protobuf", sid, metadata)
        return self._channels[topic]

    def _image_metadata(self) -> dict[str, str]:
        return {"color_order": self.color_order, "color_tag": ICC_SWAP_TAG if self.icc_tag else "none"}

    def write_images(self, camera: str, jpegs: Sequence[bytes | memoryview]) -> None:
        """Append the next frames of one camera (JPEG bytes, written as given) as one chunk."""
        channel = self._channel(contract.image_topic(camera), CompressedImage, self._image_metadata())
        frame = self._next_frame[camera]
        messages: list[tuple[int, int, tuple[bytes | memoryview, ...]]] = []
        seg = icc_segment()
        for data in jpegs:
            t = contract.frame_log_time(self.start_time_ns, frame)
            k = tag_offset(data) if self.icc_tag else -1
            parts: tuple[bytes | memoryview, ...] = (data,) if k < 0 else (data[:k], seg, data[k:])
            size = sum(len(p) for p in parts)
            messages.append((t, frame, (_image_prefix(t, camera, size), *parts)))
            for p in parts:
                self.digest.update(camera, p)
            self._tagged |= k >= 0
            frame += 1
        self._next_frame[camera] = frame
        self._w.write_chunk(channel, messages)

    def _signal_chunk(self, topic: str, message_cls: type, rows: np.ndarray, metadata: dict[str, str]) -> None:
        """One chunk of per-frame messages: each frame's timestamp field, then its encoded row."""
        channel = self._channel(topic, message_cls, metadata)
        messages = []
        for t_idx in range(len(rows)):
            t = contract.frame_log_time(self.start_time_ns, t_idx)
            messages.append((t, t_idx, (_timestamp_field(t), rows[t_idx].tobytes())))
        self._w.write_chunk(channel, messages)

    def _message_chunk(self, topic: str, message_cls: type, payloads: list[bytes], metadata: dict[str, str]) -> None:
        """One chunk of per-frame serialised messages, frame t at the frame clock's time t."""
        channel = self._channel(topic, message_cls, metadata)
        times = self._frame_times(len(payloads))
        self._w.write_chunk(channel, [(t, k, data) for k, (t, data) in enumerate(zip(times, payloads))])

    def _frame_times(self, n: int) -> list[int]:
        return [contract.frame_log_time(self.start_time_ns, k) for k in range(n)]

    def _joint_states(
        self, topic: str, position: np.ndarray, velocity: np.ndarray | None, effort: np.ndarray | None
    ) -> None:
        given = {"position": position, "velocity": velocity, "effort": effort}
        names = tuple(k for k, v in given.items() if v is not None)
        meta = (
            _signal_metadata(*names) if topic != contract.ACTION_TOPIC else {"unit.position": contract.UNITS["action"]}
        )
        arrays = [a for a in given.values() if a is not None]  # in the order of `names`
        self._signal_chunk(topic, JointStates, encode_joints(arrays, names), meta)

    def write_signals(self, signals: Signals) -> None:
        """Joint states, action and (if present) the base (velocity + integrated pose, and the pose
        as odom → base_link transforms), each topic its own chunk."""
        self._joint_states(contract.JOINT_STATES_TOPIC, signals.position, signals.velocity, signals.effort)
        self._joint_states(contract.ACTION_TOPIC, signals.action, None, None)
        if signals.base is not None:
            base_meta = _signal_metadata("base_linear", "base_angular", "base_pose")
            base_meta["pose"] = "dead reckoning of the velocities, midpoint heading (episode/odometry.py)"
            times = self._frame_times(len(signals.base))
            self._message_chunk(contract.BASE_TOPIC, Odometry, encode_odometry(signals.base, times), base_meta)
            self._message_chunk(
                contract.TF_TOPIC, FrameTransform, encode_transforms(signals.base, times), {"unit.translation": "m"}
            )

    def finish(self, info: EpisodeInfo) -> None:
        """Write the episode Metadata record and the summary. `info.image_digest` is filled in here."""
        info = dataclasses.replace(
            info,
            image_digest=self.digest.hexdigest(),
            color_order=self.color_order,
            color_tag=ICC_SWAP_TAG if self._tagged else "none",
        )
        self._w.add_metadata(contract.EPISODE_METADATA, info.to_metadata())
        self._w.finish()
