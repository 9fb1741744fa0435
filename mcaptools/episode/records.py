"""A small record-level MCAP writer: uncompressed chunks, chunk and data-section CRCs, summary.

Used by the episode writer (convert) and by rewrite (annotate, predict). It
writes the layout mcap's own Writer writes, with fewer copies of the payload
bytes, and it can continue after a verbatim copy of another file's data section.
"""

from __future__ import annotations

import os
import queue
import struct
import threading
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MSG = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<BQQQQIIQ")  # opcode, len, start, end, size, crc, len(compression)=0, records len
_COPY_BLOCK = 8 << 20


def encode(records: Iterable[object]) -> bytes:
    """Serialise mcap record objects."""
    b = RecordBuilder()
    for rec in records:
        rec.write(b)  # type: ignore[attr-defined]
    return b.end()


_Item = bytes | bytearray | memoryview | list[bytes]


def _write_all(f: BinaryIO, pieces: Sequence[bytes | bytearray | memoryview]) -> None:
    """Gathered write of many pieces: one writev per ~1000 pieces instead of a call per piece."""
    f.flush()
    fd = f.fileno()
    for i in range(0, len(pieces), 1000):
        views = [memoryview(p) for p in pieces[i : i + 1000]]
        while views:
            n = os.writev(fd, views)
            while views and n >= len(views[0]):
                n -= len(views[0])
                views.pop(0)
            if views and n:
                views[0] = views[0][n:]


class CrcFile:
    """Writes to a binary file, tracking the position and the CRC32 of everything written.

    With `background=True` the CRC and the write run in a thread (both release the
    GIL), so reading the next block of the source overlaps writing this one; `pos`
    stays exact in the caller's thread, and a write error is raised on the next call.
    """

    def __init__(self, f: BinaryIO, background: bool = False) -> None:
        self.f = f
        self.pos = 0
        self._crc = 0
        self._error: BaseException | None = None
        self._queue: queue.Queue[_Item | None] | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=8)
            self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
            self._thread.start()

    def _put(self, item: _Item) -> None:
        pieces = item if isinstance(item, list) else [item]
        for piece in pieces:
            self._crc = zlib.crc32(piece, self._crc)
        _write_all(self.f, pieces)

    def _drain(self) -> None:
        assert self._queue is not None
        while (item := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._put(item)
                except BaseException as e:  # re-raised in the caller's thread
                    self._error = e
            self._queue.task_done()

    def _raise_pending(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            self.close()
            raise err

    def write(self, data: _Item) -> None:
        """Write bytes, or a list of byte pieces (gathered into one writev)."""
        self._raise_pending()
        if self._queue is not None:
            self._queue.put(data)
        else:
            self._put(data)
        self.pos += sum(len(p) for p in data) if isinstance(data, list) else len(data)

    def wait(self) -> None:
        """Wait until everything queued so far is written; raise a pending write error."""
        if self._queue is not None:
            self._queue.join()
        self._raise_pending()

    @property
    def crc(self) -> int:
        """CRC32 of everything written so far (waits for the writer thread)."""
        self.wait()
        return self._crc

    def copy_prefix(self, src: BinaryIO, end: int, crc: int) -> None:
        """Copy src[0:end] in the kernel (copy_file_range), given the CRC32 of those bytes."""
        if self.pos != 0:
            raise ValueError("copy_prefix must come first")
        self.wait()
        self.f.flush()
        out_fd, in_fd = self.f.fileno(), src.fileno()
        done = 0
        while done < end:
            try:
                n = os.copy_file_range(in_fd, out_fd, end - done, done, done)
            except OSError:  # no in-kernel copy between these files: plain copy, CRC recomputed
                self.f.seek(0)
                self.f.truncate()
                self.copy_from(src, 0, end)
                return
            if n == 0:
                raise EOFError(f"unexpected end of file at byte {done}")
            done += n
        self.f.seek(end)
        self.pos = end
        self._crc = crc

    def sync(self) -> None:
        """Write everything queued, stop the writer thread; raise a pending write error."""
        self.close()
        self._raise_pending()

    def close(self) -> None:
        """Stop the writer thread (on success or failure)."""
        if self._thread is not None and self._queue is not None:
            self._queue.put(None)
            self._thread.join()
        self._thread = None
        self._queue = None

    def copy_from(self, src: BinaryIO, start: int, end: int) -> None:
        src.seek(start)
        left = end - start
        while left > 0:
            block = src.read(min(_COPY_BLOCK, left))
            if not block:
                raise EOFError(f"unexpected end of file at byte {end - left}")
            self.write(block)
            left -= len(block)


class RecordWriter:
    """Write an MCAP file chunk by chunk; one call of `write_chunk` is one chunk of one channel."""

    def __init__(self, f: BinaryIO, background: bool = False) -> None:
        self.out = CrcFile(f, background=background)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: dict[int, int] = defaultdict(int)
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self._pending: dict[int, list[object]] = defaultdict(list)  # records to put in a channel's next chunk

    def start(self, library: str) -> None:
        self.out.write(MAGIC)
        self.out.write(encode([Header(profile="", library=library)]))

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        for sid, s in self.schemas.items():
            if s.name == name and s.encoding == encoding and s.data == data:
                return sid
        sid = max(self.schemas, default=0) + 1
        self.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=data)
        return sid

    def add_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        cid = max(self.channels, default=0) + 1
        self.channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata={})
        # The channel's first chunk carries its schema and channel records, so the chunk is
        # self-contained: dropping another chunk later never orphans this channel.
        self._pending[cid] = [self.schemas[schema_id], self.channels[cid]]
        return cid

    def write_chunk(self, channel_id: int, messages: Iterable[tuple[int, int, bytes | Sequence[bytes]]]) -> None:
        """One uncompressed chunk of (log_time, sequence, payload) messages, and its message index.

        A payload may be a sequence of byte pieces (e.g. a protobuf prefix and the JPEG
        bytes), written as they are: the JPEG is never copied in user space.
        """
        head = encode(self._pending.pop(channel_id, []))
        pieces: list[bytes] = [head]
        index: list[tuple[int, int]] = []
        offset = len(head)
        t_min, t_max = 1 << 64, 0
        for log_time, seq, data in messages:
            parts = (data,) if isinstance(data, (bytes, bytearray, memoryview)) else data
            size = sum(len(p) for p in parts)
            index.append((log_time, offset))
            pieces.append(_MSG.pack(Opcode.MESSAGE, 22 + size, channel_id, seq, log_time, log_time))
            pieces.extend(parts)
            offset += 31 + size
            t_min = min(t_min, log_time)
            t_max = max(t_max, log_time)
        if not index:
            return
        records_len = offset
        # The chunk CRC is computed here and the data-section CRC in the writer thread:
        # the two passes over the bytes run on two cores.
        crc = 0
        for piece in pieces:
            crc = zlib.crc32(piece, crc)
        header = _CHUNK_HEAD.pack(Opcode.CHUNK, 40 + records_len, t_min, t_max, records_len, crc, 0, records_len)
        trailer = encode([MessageIndex(channel_id=channel_id, records=index)])
        start = self.out.pos
        chunk_length = len(header) + records_len
        mi_start = start + chunk_length
        self.out.write([header, *pieces, trailer])
        self.chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_min,
                message_end_time=t_max,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets={channel_id: mi_start},
                message_index_length=len(trailer),
                compression="",
                compressed_size=records_len,
                uncompressed_size=records_len,
            )
        )
        self.counts[channel_id] += len(index)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        rec = encode([Metadata(name=name, metadata=dict(data))])
        self.metadata_indexes.append(MetadataIndex(offset=self.out.pos, length=len(rec), name=name))
        self.out.write(rec)

    def finish(self) -> None:
        """DataEnd with the data-section CRC, the summary, summary offsets, footer and magic."""
        self.out.write(encode([DataEnd(data_section_crc=self.out.crc)]))
        summary_start = self.out.pos
        stats = Statistics(
            message_count=sum(self.counts.values()),
            schema_count=len(self.schemas),
            channel_count=len(self.channels),
            attachment_count=0,
            metadata_count=len(self.metadata_indexes),
            chunk_count=len(self.chunk_indexes),
            message_start_time=min((c.message_start_time for c in self.chunk_indexes), default=0),
            message_end_time=max((c.message_end_time for c in self.chunk_indexes), default=0),
            channel_message_counts=dict(self.counts),
        )
        groups = [
            (Opcode.SCHEMA, list(self.schemas.values())),
            (Opcode.CHANNEL, list(self.channels.values())),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self.chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self.metadata_indexes),
        ]
        body = bytearray()
        offsets: list[SummaryOffset] = []
        for opcode, records in groups:
            data = encode(records)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + len(body), group_length=len(data)))
            body += data
        summary_offset_start = summary_start + len(body)
        body += encode(offsets)
        crc = zlib.crc32(body)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self.out.write(bytes(body))
        self.out.write(encode([Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)]))
        self.out.write(MAGIC)
        self.out.sync()

    def close(self) -> None:
        self.out.close()
