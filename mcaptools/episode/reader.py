"""Read mcapprog episodes: metadata, signal arrays, annotation, random access to frames.

Frame access uses the MCAP message indexes (one pread per chunk, once per camera)
and then one pread per frame: no scan, no chunk decompression. The file
descriptor is opened lazily per process, so a reader survives fork (DataLoader
workers). numpy is imported by the methods that need it: opening an episode (summary
and metadata) does without, so annotate starts copying the file while numpy loads.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import ChunkIndex, Metadata
from mcap.summary import Summary

from mcaptools import contract
from mcaptools.contract import EpisodeInfo, Segment, Signals
from mcaptools.episode.wire import MAGIC as _MAGIC
from mcaptools.episode.wire import MESSAGE_HEADER, MESSAGE_INDEX_HEADER, RECORD_PREFIX, chunk_records_offset
from mcaptools.errors import EpisodeError

if TYPE_CHECKING:
    import numpy as np

_OP_MESSAGE = 0x05
_OP_MESSAGE_INDEX = 0x07
_PREFIX = RECORD_PREFIX.size
_MSG_HEADER = MESSAGE_HEADER.size


def _chunk_records_start(ci: ChunkIndex) -> int:
    """File offset of the first record inside an (uncompressed) chunk."""
    return ci.chunk_start_offset + chunk_records_offset(ci.compression)


class EpisodeReader:
    """One mcapprog episode file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None
        self._pid = -1
        self._frame_index: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.bytes_read = 0  # bytes fetched through pread (frames, indexes, signal chunks)
        try:
            with open(self.path, "rb") as f:
                head = f.read(8)
                if head != _MAGIC:
                    raise EpisodeError(self.path, "not an MCAP file (bad magic)")
                f.seek(-8, os.SEEK_END)
                if f.read(8) != _MAGIC:
                    raise EpisodeError(self.path, "incomplete MCAP file (no footer magic; truncated?)")
                f.seek(0)
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None:
                    raise EpisodeError(self.path, "MCAP file has no summary section")
                metadata = {m.name: m for m in reader.iter_metadata()}
        except OSError as e:
            raise EpisodeError(self.path, f"cannot read: {e.strerror or e}") from e
        except (McapError, struct.error, ValueError) as e:
            raise EpisodeError(self.path, f"corrupt MCAP file: {e}") from e
        self.summary: Summary = summary
        self._metadata: dict[str, Metadata] = metadata
        if contract.EPISODE_METADATA not in metadata:
            raise EpisodeError(self.path, f"not an mcapprog episode (no '{contract.EPISODE_METADATA}' metadata)")
        try:
            self.info = EpisodeInfo.from_metadata(dict(metadata[contract.EPISODE_METADATA].metadata))
        except (TypeError, ValueError, KeyError) as e:
            raise EpisodeError(self.path, f"bad '{contract.EPISODE_METADATA}' metadata: {e}") from e
        self._topic_channel = {ch.topic: ch.id for ch in summary.channels.values()}

    # --- basic facts ---------------------------------------------------------
    @property
    def frame_count(self) -> int:
        return self.info.frame_count

    @property
    def topics(self) -> set[str]:
        return set(self._topic_channel)

    def metadata(self, name: str) -> dict[str, str] | None:
        rec = self._metadata.get(name)
        return dict(rec.metadata) if rec is not None else None

    @property
    def segment(self) -> Segment | None:
        """The annotated action, or None if the episode is not annotated."""
        ann = self.metadata(contract.ANNOTATION_METADATA)
        if ann is None or "segment" not in ann:
            return None
        try:
            seg = Segment.from_json(json.loads(ann["segment"]))
        except ValueError as e:  # json's errors are ValueErrors too
            raise EpisodeError(self.path, f"bad '{contract.ANNOTATION_METADATA}' segment: {e}") from e
        if seg.end_frame >= self.info.frame_count:
            raise EpisodeError(
                self.path,
                f"bad '{contract.ANNOTATION_METADATA}' segment: end frame {seg.end_frame} is past the last frame",
            )
        return seg

    # --- file access ---------------------------------------------------------
    def _file(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd = os.open(self.path, os.O_RDONLY)
            self._pid = os.getpid()
        return self._fd

    def _pread(self, length: int, offset: int) -> bytes:
        data = os.pread(self._file(), length, offset)
        self.bytes_read += len(data)
        if len(data) != length:
            raise EpisodeError(self.path, f"short read at byte {offset} (file truncated?)")
        return data

    def close(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd = None

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, t: type[BaseException] | None, v: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_fd"] = None
        return state

    # --- messages ------------------------------------------------------------
    def message_offsets(self, topic: str) -> tuple[np.ndarray, np.ndarray]:
        """(log_times, absolute file offsets of Message records) of a topic, from the indexes."""
        if topic in self._frame_index:
            return self._frame_index[topic]
        import numpy as np

        channel = self._topic_channel.get(topic)
        if channel is None:
            raise EpisodeError(self.path, f"no topic {topic}")
        times: list[np.ndarray] = []
        offsets: list[np.ndarray] = []
        for ci in self.summary.chunk_indexes:
            mi_offset = ci.message_index_offsets.get(channel)
            if mi_offset is None:
                continue
            if ci.compression:
                raise EpisodeError(self.path, f"chunk at {ci.chunk_start_offset} is compressed")
            head = self._pread(MESSAGE_INDEX_HEADER.size, mi_offset)
            if head[0] != _OP_MESSAGE_INDEX:
                raise EpisodeError(self.path, f"bad message index at byte {mi_offset}")
            n_bytes = MESSAGE_INDEX_HEADER.unpack(head)[3]
            pairs = np.frombuffer(self._pread(n_bytes, mi_offset + MESSAGE_INDEX_HEADER.size), dtype="<u8").reshape(
                -1, 2
            )
            times.append(pairs[:, 0].astype(np.int64))
            offsets.append(pairs[:, 1].astype(np.int64) + _chunk_records_start(ci))
        t = np.concatenate(times) if times else np.zeros(0, np.int64)
        o = np.concatenate(offsets) if offsets else np.zeros(0, np.int64)
        order = np.argsort(t, kind="stable")
        self._frame_index[topic] = (t[order], o[order])
        return self._frame_index[topic]

    def _message_data(self, offset: int) -> bytes:
        head = self._pread(_PREFIX, offset)
        if head[0] != _OP_MESSAGE:
            raise EpisodeError(self.path, f"no message record at byte {offset}")
        length = RECORD_PREFIX.unpack(head)[1]
        return self._pread(length - (_MSG_HEADER - _PREFIX), offset + _MSG_HEADER)

    def jpeg(self, camera: str, frame: int) -> bytes:
        """JPEG bytes of frame `frame` of `camera` (direct read through the message index)."""
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        if camera not in self.info.cameras:
            raise EpisodeError(self.path, f"no camera {camera!r} (has {', '.join(self.info.cameras)})")
        _, offsets = self.message_offsets(contract.image_topic(camera))
        if not 0 <= frame < len(offsets):
            raise EpisodeError(self.path, f"frame {frame} out of range 0..{len(offsets) - 1}")
        return CompressedImage.FromString(self._message_data(int(offsets[frame]))).data

    def frames_digest(self) -> str:
        """`image_digest` recomputed from the JPEG bytes the file holds now (the writer's
        ImageDigest): equal to `info.image_digest` unless frames were edited after writing. Reads
        every frame: ~1 GB/s from the page cache (an 18 MB sample episode: 20-40 ms)."""
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        from mcaptools.episode.writer import ImageDigest

        digest = ImageDigest(self.info.cameras)
        for camera in self.info.cameras:
            for payload in self.iter_topic(contract.image_topic(camera)):
                digest.update(camera, CompressedImage.FromString(payload).data)
        return digest.hexdigest()

    def iter_topic(self, topic: str) -> list[bytes]:
        """Raw message payloads of a topic, in log-time order: one read per chunk holding it."""
        channel = self._topic_channel.get(topic)
        if channel is None:
            raise EpisodeError(self.path, f"no topic {topic}")
        found: list[tuple[int, int, bytes]] = []
        for ci in self.summary.chunk_indexes:
            if channel not in ci.message_index_offsets:
                continue
            if ci.compression:
                raise EpisodeError(self.path, f"chunk at {ci.chunk_start_offset} is compressed")
            buf = memoryview(self._pread(ci.uncompressed_size, _chunk_records_start(ci)))
            pos = 0
            while pos < len(buf):
                op = buf[pos]
                _, length = RECORD_PREFIX.unpack_from(buf, pos)
                if op == _OP_MESSAGE:
                    _, _, ch, seq, log_time, _ = MESSAGE_HEADER.unpack_from(buf, pos)
                    if ch == channel:
                        data = bytes(buf[pos + _MSG_HEADER : pos + _PREFIX + length])
                        found.append((log_time, seq, data))
                pos += _PREFIX + length
        found.sort(key=lambda x: (x[0], x[1]))
        return [d for _, _, d in found]

    def signals(self) -> Signals:
        """Joint states, action and base velocity as float32 arrays; reads only signal chunks."""
        import numpy as np

        from mcaptools.episode.odometry import decode_base

        n = self.frame_count
        # Fields the source lacked were not written (metadata `absent`): they come back as None.
        fields = tuple(f for f in contract.JOINT_FIELDS if contract.ABSENT_NAMES.get(f) not in self.info.absent)
        rows = self._topic_rows(contract.JOINT_STATES_TOPIC, n)
        joints = dict(zip(fields, _joint_fields(self.path, contract.JOINT_STATES_TOPIC, rows, fields)))
        (act,) = _joint_fields(
            self.path, contract.ACTION_TOPIC, self._topic_rows(contract.ACTION_TOPIC, n), ("position",)
        )
        base = None
        if contract.BASE_TOPIC in self._topic_channel:
            base = decode_base(self._topic_rows(contract.BASE_TOPIC, n))

        def f32(name: str) -> np.ndarray | None:
            return joints[name].astype(np.float32) if name in joints else None

        return Signals(
            position=f32("position"),
            velocity=f32("velocity"),
            effort=f32("effort"),
            action=act.astype(np.float32),
            base=base.astype(np.float32) if base is not None else None,
            derived=dict(self.info.derived),
        )

    def _topic_rows(self, topic: str, n: int) -> list[bytes]:
        if topic not in self._topic_channel:
            raise EpisodeError(self.path, f"not an mcapprog episode: no {topic} topic")
        rows = self.iter_topic(topic)
        if len(rows) != n:
            raise EpisodeError(self.path, f"{topic} has {len(rows)} messages, expected {n}")
        return rows

    def progress(self, topic: str = contract.PROGRESS_TOPIC) -> np.ndarray | None:
        """Per-frame progress values of a progress channel (annotation or prediction)."""
        if topic not in self._topic_channel:
            return None
        import numpy as np

        values: list[float] = []
        for k, data in enumerate(self.iter_topic(topic)):
            try:
                value = json.loads(data).get("progress")
            except (ValueError, RecursionError, AttributeError):  # not JSON, or no JSON object
                value = None
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise EpisodeError(self.path, f"{topic} message {k} has no numeric 'progress' value")
            values.append(value)
        return np.array(values, np.float32)


def _joint_fields(path: Path, topic: str, messages: list[bytes], fields: tuple[str, ...]) -> list[np.ndarray]:
    """(T, 14) arrays of the given JointState fields: vectorised for mcapprog's own layout,
    protobuf for anything else (a message that is no JointStates of the 14 joints is an EpisodeError)."""
    import numpy as np

    from mcaptools.episode.jointstates import decode_joints

    fast = decode_joints(messages, fields)
    if fast is not None:
        return [fast[:, i] for i in range(len(fields))]
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from google.protobuf.message import DecodeError

    out = [np.zeros((len(messages), contract.N_JOINTS)) for _ in fields]
    for t, data in enumerate(messages):
        try:
            joints = list(JointStates.FromString(data).joints)
        except DecodeError:
            raise EpisodeError(path, f"{topic} message {t} is not a foxglove.JointStates") from None
        by_name = {j.name: j for j in joints}
        if all(n in by_name for n in contract.JOINT_NAMES):  # another writer's joint order
            joints = [by_name[n] for n in contract.JOINT_NAMES]
        if len(joints) != contract.N_JOINTS:
            raise EpisodeError(
                path, f"{topic} message {t} has {len(joints)} joints, expected the {contract.N_JOINTS} of the contract"
            )
        for i, f in enumerate(fields):
            out[i][t] = [getattr(j, f) for j in joints]
    return out
