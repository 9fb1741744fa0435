"""Replace whole channels and metadata records of an MCAP file, keeping everything else.

`mcap` 1.6 has no append mode and a full rewrite re-serialises every image, so
this works on raw records instead: the bytes of the data section up to the first
record being replaced are copied verbatim (computing the data-section CRC on the
way), later kept chunks and metadata records are copied as raw bytes with their
index offsets shifted, then the new channels (one uncompressed chunk each) and
metadata records are written, then a fresh summary. Annotate and predict put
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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import xxhash
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, ChunkIndex, MetadataIndex, Schema
from mcap.summary import Summary

from mcaptools import contract
from mcaptools.atomic import atomic_write
from mcaptools.episode.records import MAGIC, RecordWriter
from mcaptools.episode.schemas import json_schema_bytes
from mcaptools.errors import EpisodeError

_DATA_END_SIZE = 1 + 8 + 4
_FOOTER_AND_MAGIC = 1 + 8 + 8 + 8 + 4 + 8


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
    path = Path(path)
    drop_topics = set(drop_topics) | {c.topic for c in channels}
    metadata = dict(metadata or {})
    drop_metadata = set(drop_metadata) | set(metadata) | {CHECKPOINT_METADATA}
    try:
        src = open(path, "rb")
    except OSError as e:
        raise EpisodeError(path, f"cannot read: {e.strerror or e}") from e
    with src:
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
        data_end = summary_start - _DATA_END_SIZE
        src.seek(data_end)
        data_end_record = src.read(_DATA_END_SIZE)
        if data_end_record[:1] != bytes([Opcode.DATA_END]):
            raise EpisodeError(path, "no DataEnd record before the summary")
        known_crcs = _checkpoints(reader, summary, src)
        (old_crc,) = struct.unpack_from("<I", data_end_record, 9)
        if old_crc:
            known_crcs[data_end] = old_crc

        dropped_ch = {cid for cid, ch in summary.channels.items() if ch.topic in drop_topics}
        kept_ch = {cid: ch for cid, ch in summary.channels.items() if cid not in dropped_ch}
        used_schemas = {ch.schema_id for ch in kept_ch.values()}
        kept_schemas = {sid: s for sid, s in summary.schemas.items() if sid in used_schemas}

        # Units of the data section: (start, end, kind, index record).
        units: list[tuple[int, int, str, object]] = []
        for ci in summary.chunk_indexes:
            chans = set(ci.message_index_offsets)
            drop = bool(chans) and chans <= dropped_ch
            if chans & dropped_ch and not drop:
                raise EpisodeError(path, "a chunk mixes replaced and kept channels; cannot rewrite")
            end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
            units.append((ci.chunk_start_offset, end, "drop" if drop else "chunk", ci))
        for mi in summary.metadata_indexes:
            kind = "drop" if mi.name in drop_metadata else "meta"
            units.append((mi.offset, mi.offset + mi.length, kind, mi))
        if summary.attachment_indexes:
            raise EpisodeError(path, "attachments are not supported by mcapprog rewrite")
        units.sort(key=lambda u: u[0])
        cut = min((u[0] for u in units if u[2] == "drop"), default=data_end)

        try:
            with atomic_write(path) as f:
                w = RecordWriter(f, background=True)
                try:
                    _copy_and_append(w, src, cut, known_crcs.get(cut), units, summary, kept_schemas, kept_ch, channels, metadata)
                finally:
                    w.close()
        except EOFError as e:
            raise EpisodeError(path, f"truncated MCAP file: {e}") from e


def _copy_and_append(
    w: RecordWriter,
    src: BinaryIO,
    cut: int,
    cut_crc: int | None,
    units: list[tuple[int, int, str, object]],
    summary: Summary,
    kept_schemas: dict[int, Schema],
    kept_ch: dict[int, Channel],
    channels: Sequence[NewChannel],
    metadata: Mapping[str, Mapping[str, str]],
) -> None:
    if cut_crc is not None:
        w.out.copy_prefix(src, cut, cut_crc)  # in the kernel; CRC known from the last rewrite
    else:
        w.out.copy_from(src, 0, cut)
    checkpoints: dict[int, int] = {}

    def checkpoint() -> None:
        checkpoints[w.out.pos] = w.out.crc

    for start, end, kind, index in units:
        if kind == "drop":
            continue
        shift = 0
        if start >= cut:  # a kept unit after the cut: copy its raw bytes, shift its offsets
            checkpoint()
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
            assert isinstance(index, MetadataIndex)
            w.metadata_indexes.append(dataclasses.replace(index, offset=index.offset + shift))
    w.schemas.update(kept_schemas)
    w.channels.update(kept_ch)
    if summary.statistics is not None:
        for cid, n in summary.statistics.channel_message_counts.items():
            if cid in kept_ch:
                w.counts[cid] = n
    for nc in channels:
        checkpoint()
        sid = w.add_schema(nc.schema_name, nc.schema_encoding, nc.schema_data)
        cid = w.add_channel(nc.topic, nc.message_encoding, sid)
        w.write_chunk(cid, [(t, seq, data) for seq, (t, data) in enumerate(nc.messages)])
    for name, data in metadata.items():
        checkpoint()
        w.add_metadata(name, data)
    checkpoint()
    w.out.wait()
    w.add_metadata(CHECKPOINT_METADATA, _checkpoint_record(checkpoints, w.out.f))
    w.finish()


# The data-section CRC at the start of each unit a rewrite appended, so that the next rewrite,
# which cuts at one of them, copies the prefix in the kernel instead of reading it for the CRC.
# Each entry also holds a hash of the 4 KiB before its offset: a file changed by another tool
# does not match, and then the CRC is computed by reading.
CHECKPOINT_METADATA = contract.CHECKPOINT_METADATA
_GUARD = 4096


def _guard(f: BinaryIO, offset: int) -> str:
    start = max(0, offset - _GUARD)
    return xxhash.xxh3_64_hexdigest(os.pread(f.fileno(), offset - start, start))


def _checkpoint_record(checkpoints: dict[int, int], f: BinaryIO) -> dict[str, str]:
    f.flush()
    entries = [[off, crc, _guard(f, off)] for off, crc in sorted(checkpoints.items())]
    return {"checkpoints": json.dumps(entries)}


def _checkpoints(reader: object, summary: Summary, src: BinaryIO) -> dict[int, int]:
    if not any(mi.name == CHECKPOINT_METADATA for mi in summary.metadata_indexes):
        return {}
    out: dict[int, int] = {}
    for m in reader.iter_metadata():  # type: ignore[attr-defined]
        if m.name != CHECKPOINT_METADATA:
            continue
        try:
            for off, crc, guard in json.loads(m.metadata["checkpoints"]):
                if _guard(src, int(off)) == guard:
                    out[int(off)] = int(crc)
        except (KeyError, ValueError, TypeError):
            return {}
    return out


def write_progress_channel(
    path: str | Path,
    *,
    topic: str,
    values: Sequence[float],
    metadata_name: str,
    metadata: Mapping[str, str],
    phases: Sequence[str] | None = None,
    extra_channels: Sequence[NewChannel] = (),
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
    messages = []
    for k, v in enumerate(values):
        msg: dict[str, object] = {"frame": k, "progress": float(v)}
        msg["phase"] = phases[k] if phases is not None else "during"
        messages.append((contract.frame_log_time(info.start_time_ns, k), msg))
    replace_channels(
        path,
        drop_topics=[topic, *(c.topic for c in extra_channels)],
        drop_metadata=[metadata_name],
        channels=[json_channel(topic, contract.PROGRESS_JSON_SCHEMA, messages), *extra_channels],
        metadata={metadata_name: metadata},
    )
