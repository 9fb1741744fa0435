"""Replace whole channels and metadata records of an MCAP file, keeping everything else.

`mcap` 1.6 has no append mode and a full rewrite re-serialises every image, so
this works on raw records instead: the bytes of the data section up to the first
record being replaced are copied verbatim in the kernel, later kept chunks and
metadata records are copied as raw bytes with their index offsets shifted, then
the new channels (one uncompressed chunk each) and metadata records are written,
then a fresh summary. A rewritten file's data-section CRC is 0, which the MCAP
spec defines as "not available" (mcap's own writer writes 0 by default, readers
skip the check): every chunk keeps its own CRC, so every message stays verified. Annotate and predict put
their channels last, so a re-run copies the converted data and rewrites only the
tail. The result goes to a temp file beside the target, is fsynced and renamed:
a crash leaves the old file or the new one, never a broken one.

Requirement on the input: no chunk mixes a replaced channel with a kept one
(mcapprog writes one topic per chunk).
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import ChunkIndex, MetadataIndex

from mcaptools import contract
from mcaptools.atomic import AtomicFile
from mcaptools.episode.records import DATA_END_SIZE, FOOTER_SIZE, MAGIC, RecordWriter
from mcaptools.episode.schemas import json_schema_bytes
from mcaptools.errors import EpisodeError

_FOOTER_AND_MAGIC = FOOTER_SIZE + len(MAGIC)
# Rewrites before contract version 3 kept data-section CRCs in this record; a rewrite drops it.
_LEGACY_METADATA = "mcapprog.crc_checkpoints"


@dataclass
class NewChannel:
    """A channel to write: its schema and all of its messages as (log_time, payload)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    messages: Sequence[tuple[int, bytes]]


def json_channel(topic: str, schema: dict, messages: Iterable[tuple[int, dict]]) -> NewChannel:
    """A JSON-encoded channel with a JSON schema (with `properties`, as Foxglove requires)."""
    return NewChannel(
        topic=topic,
        schema_name=schema["title"],
        schema_encoding="jsonschema",
        schema_data=json_schema_bytes(schema),
        message_encoding="json",
        messages=[(t, json.dumps(m, separators=(",", ":")).encode()) for t, m in messages],
    )


def replace_channels(
    path: str | Path,
    *,
    drop_topics: Iterable[str],
    drop_metadata: Iterable[str],
    channels: Sequence[NewChannel] = (),
    metadata: Mapping[str, Mapping[str, str]] | None = None,
) -> None:
    """Atomically rewrite `path` without the dropped topics/metadata, plus the new ones."""
    metadata = dict(metadata or {})
    with Rewrite(
        path,
        drop_topics=[*drop_topics, *(c.topic for c in channels)],
        drop_metadata=[*drop_metadata, *metadata],
    ) as rw:
        rw.commit(channels, metadata)


class Rewrite:
    """One prepared rewrite of an MCAP file, in two steps so that the copy overlaps other work.

    Opening it reads the summary, decides what stays, and starts copying the part that
    stays into a temp file beside the file, in a thread (the copy runs in the kernel);
    meanwhile the caller computes the new channels. `commit` appends them with a fresh
    summary, fsyncs and renames; leaving the `with` block without a commit removes the
    temp file, and the file at `path` is as it was.
    """

    def __init__(self, path: str | Path, *, drop_topics: Iterable[str], drop_metadata: Iterable[str]) -> None:
        self.path = Path(path)
        self.drop_topics = set(drop_topics)
        self.drop_metadata = set(drop_metadata) | {_LEGACY_METADATA}
        try:
            self._src = open(self.path, "rb")
        except OSError as e:
            raise EpisodeError(self.path, f"cannot read: {e.strerror or e}") from e
        try:
            self._plan()
            self._out = AtomicFile(self.path, follow_symlinks=True)
        except OSError as e:
            self._src.close()
            raise EpisodeError(self.path, f"cannot write beside it: {e.strerror or e}") from e
        except BaseException:
            self._src.close()
            raise
        self._w = RecordWriter(self._out.file, data_crc=False)
        self._error: BaseException | None = None
        self._done = False
        self._stop = threading.Event()  # set when closed without a commit: the copy ends early
        self._copier = threading.Thread(target=self._copy_kept, name="mcap-rewrite-copy", daemon=True)
        self._copier.start()

    def _plan(self) -> None:
        src, path = self._src, self.path
        try:
            reader = make_reader(src)
            summary = reader.get_summary()
            src.seek(-_FOOTER_AND_MAGIC, os.SEEK_END)
            tail = src.read()
        except (McapError, struct.error, ValueError, OSError) as e:
            raise EpisodeError(path, f"corrupt MCAP file: {e}") from e
        if summary is None or tail[-8:] != MAGIC:
            raise EpisodeError(path, "incomplete MCAP file (no summary)")
        summary_start = struct.unpack_from("<Q", tail, 1 + 8)[0]
        data_end = summary_start - DATA_END_SIZE
        src.seek(data_end)
        if src.read(1) != bytes([Opcode.DATA_END]):
            raise EpisodeError(path, "no DataEnd record before the summary")

        dropped_ch = {cid for cid, ch in summary.channels.items() if ch.topic in self.drop_topics}
        self._kept_ch = {cid: ch for cid, ch in summary.channels.items() if cid not in dropped_ch}
        used_schemas = {ch.schema_id for ch in self._kept_ch.values()}
        self._kept_schemas = {sid: s for sid, s in summary.schemas.items() if sid in used_schemas}

        # Units of the data section: (start, end, kind, index record).
        units: list[tuple[int, int, str, ChunkIndex | MetadataIndex]] = []
        for ci in summary.chunk_indexes:
            chans = set(ci.message_index_offsets)
            drop = bool(chans) and chans <= dropped_ch
            if chans & dropped_ch and not drop:
                raise EpisodeError(path, "a chunk mixes replaced and kept channels; cannot rewrite")
            end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
            units.append((ci.chunk_start_offset, end, "drop" if drop else "chunk", ci))
        for mi in summary.metadata_indexes:
            kind = "drop" if mi.name in self.drop_metadata else "meta"
            units.append((mi.offset, mi.offset + mi.length, kind, mi))
        if summary.attachment_indexes:
            raise EpisodeError(path, "attachments are not supported by mcapprog rewrite")
        units.sort(key=lambda u: u[0])
        self._units = units
        self._summary = summary
        self._cut = min((u[0] for u in units if u[2] == "drop"), default=data_end)

    def _copy_kept(self) -> None:
        """In the copy thread: the kept data section, verbatim up to the cut, kept units
        after it with their index offsets shifted."""
        try:
            self._copy_kept_units()
        except BaseException as e:  # re-raised by commit
            self._error = e

    def _copy_kept_units(self) -> None:
        w, src, cut = self._w, self._src, self._cut
        w.out.copy_prefix(src, cut, drop_source=True, stop=self._stop.is_set)
        for start, end, kind, index in self._units:
            if kind == "drop":
                continue
            shift = 0
            if start >= cut:  # a kept unit after the cut: copy its raw bytes, shift its offsets
                shift = w.out.pos - start
                w.out.copy_from(src, start, end)
            if isinstance(index, ChunkIndex):
                w.chunk_indexes.append(
                    dataclasses.replace(
                        index,
                        chunk_start_offset=index.chunk_start_offset + shift,
                        message_index_offsets={k: v + shift for k, v in index.message_index_offsets.items()},
                    )
                )
            else:
                w.metadata_indexes.append(dataclasses.replace(index, offset=index.offset + shift))

    def commit(
        self, channels: Sequence[NewChannel] = (), metadata: Mapping[str, Mapping[str, str]] | None = None
    ) -> None:
        """Append the new channels and metadata records, then fsync and rename over the file."""
        metadata = dict(metadata or {})
        if not {c.topic for c in channels} <= self.drop_topics or not set(metadata) <= self.drop_metadata:
            raise ValueError("a new channel or metadata record was not dropped when the rewrite began")
        self._copier.join()
        try:
            if self._error is not None:
                raise self._error
            self._append(channels, metadata)
            self._out.commit()
        except EOFError as e:
            raise EpisodeError(self.path, f"truncated MCAP file: {e}") from e
        except OSError as e:
            raise EpisodeError(self.path, f"write failed: {e.strerror or e}") from e
        self._done = True

    def _append(self, channels: Sequence[NewChannel], metadata: Mapping[str, Mapping[str, str]]) -> None:
        w = self._w
        w.schemas.update(self._kept_schemas)
        w.channels.update(self._kept_ch)
        if self._summary.statistics is not None:
            for cid, n in self._summary.statistics.channel_message_counts.items():
                if cid in self._kept_ch:
                    w.counts[cid] = n
        for nc in channels:
            sid = w.add_schema(nc.schema_name, nc.schema_encoding, nc.schema_data)
            cid = w.add_channel(nc.topic, nc.message_encoding, sid)
            w.write_chunk(cid, [(t, seq, data) for seq, (t, data) in enumerate(nc.messages)])
        for name, data in metadata.items():
            w.add_metadata(name, data)
        w.finish()

    def close(self) -> None:
        """Remove the temp file unless committed; close the source."""
        if not self._done:
            self._stop.set()
        self._copier.join()
        if not self._done:
            self._out.abort()
            self._src.close()
            return
        # Closing the last descriptor of the replaced file frees its blocks: ~50 ms per
        # 300 MB here. A thread does it while the caller goes on (the process still waits
        # for it before it exits).
        threading.Thread(target=self._src.close, name="mcap-rewrite-release", daemon=True).start()

    def __enter__(self) -> Rewrite:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress_channel(
    topic: str, values: Sequence[float], start_time_ns: int, phases: Sequence[str] | None = None
) -> NewChannel:
    """A per-frame progress channel: one JSON message per frame on the frame clock."""
    messages = []
    for k, v in enumerate(values):
        msg: dict[str, object] = {"frame": k, "progress": float(v)}
        msg["phase"] = phases[k] if phases is not None else "during"
        messages.append((contract.frame_log_time(start_time_ns, k), msg))
    return json_channel(topic, contract.PROGRESS_JSON_SCHEMA, messages)


def write_progress_channel(
    path: str | Path,
    *,
    topic: str,
    values: Sequence[float],
    metadata_name: str,
    metadata: Mapping[str, str],
    phases: Sequence[str] | None = None,
    info: contract.EpisodeInfo | None = None,
) -> None:
    """Write (or replace) a per-frame progress channel and its metadata record.

    `info` is the episode's metadata if the caller has it (saves reading it again).
    """
    if info is None:
        from mcaptools.episode.reader import EpisodeReader

        with EpisodeReader(path) as r:
            info = r.info
    if len(values) != info.frame_count:
        raise EpisodeError(path, f"{len(values)} progress values for {info.frame_count} frames")
    replace_channels(
        path,
        drop_topics=[topic],
        drop_metadata=[metadata_name],
        channels=[progress_channel(topic, values, info.start_time_ns, phases)],
        metadata={metadata_name: metadata},
    )
