"""A small record-level MCAP writer: uncompressed chunks, chunk and data-section CRCs, summary.

Used by the episode writer (convert) and by rewrite (annotate, predict). It
writes the layout mcap's own Writer writes, with fewer copies of the payload
bytes, and it can continue after a verbatim copy of another file's data section.
"""

from __future__ import annotations

import errno
import os
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import BinaryIO

from isal.isal_zlib import crc32, crc32_combine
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

from mcaptools.episode.wire import (
    CHUNK_FIXED,
    CHUNK_HEADER,
    DATA_END,
    FOOTER,
    FOOTER_CRC_PREFIX,
    MAGIC,
    MESSAGE_FIXED,
    MESSAGE_HEADER,
    RECORD_PREFIX,
)

# Why not mcap.Writer. Measured 2026-12-24 on the 2-core AMD EPYC VM (loaded: a benchmark ran
# beside it), niced: the 10,500 messages (291 MB) of a 1500-frame sample episode (mcaptools.sample,
# camera noise as bench/common.REAL_NOISE) written to a file, medians of 7 interleaved runs: this
# writer 0.17 s (best 0.11 s), mcap.Writer 0.48 s, uncompressed with 8 MiB chunks (best 0.42 s) or
# with its defaults; a whole convert of that episode took 0.31 s. (The figures, one episode:
# 0.21 s against 1.10 s.) Nor could mcap.Writer write this layout: it cuts chunks by size, where
# the contract has one topic per chunk, a chunk per write_chunk call (the bytes convert's tests
# pin), and it cannot go on after copy_prefix's verbatim data section (rewrite: annotate, predict).
DATA_END_SIZE = DATA_END.size
FOOTER_SIZE = FOOTER.size
_COPY_BLOCK = 8 << 20


def encode(records: Iterable[object]) -> bytes:
    """Serialise mcap record objects."""
    b = RecordBuilder()
    for rec in records:
        rec.write(b)  # type: ignore[attr-defined]
    return b.end()


_Piece = bytes | bytearray | memoryview
_Item = _Piece | list[_Piece]


def _write_all(f: BinaryIO, pieces: Sequence[_Piece]) -> None:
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


def _writeback_starter() -> Callable[[int, int, int, int], int] | None:
    """libc's sync_file_range (Linux), or None where there is none."""
    try:
        import ctypes

        fn = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    return fn


# Measured (issue 13; annotate of a 292 MB episode, whole process, interleaved medians of 5 on the
# loaded 2-core VM): 1.38 s with sync_file_range and the source's pages dropped (copy_prefix
# drop_source), 1.96 s with neither; cp + sync of the file 0.42 s. Runs spread ±40 %.
_NO_KERNEL_COPY = {errno.EXDEV, errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EBADF}
_SYNC_FILE_RANGE_WRITE = 2
_WRITEBACK_BYTES = 32 << 20


class CrcFile:
    """Writes to a binary file, tracking the position and (`track_crc`) the CRC32 of everything
    written.

    A caller that already has the CRC of what it writes passes it, and the bytes are
    not read again (crc32_combine). Every 32 MB the kernel is asked to start writing
    what came before to disk (sync_file_range: starts the writes, does not wait for
    them), so the disk works while the source is read and the closing fsync has little
    left to wait for.
    """

    def __init__(self, f: BinaryIO, track_crc: bool = True) -> None:
        self.f = f
        self.pos = 0
        self.crc = 0
        self.track_crc = track_crc
        self._writeback_from = 0
        self._writeback = _writeback_starter()

    def write(self, data: _Item, crc: int | None = None) -> None:
        """Write bytes, or a list of byte pieces (gathered into one writev); `crc` is their
        CRC32 if the caller has it."""
        pieces = data if isinstance(data, list) else [data]
        size = sum(len(p) for p in pieces)
        if self.track_crc:
            if crc is None:
                crc = 0
                for piece in pieces:
                    crc = crc32(piece, crc)
            self.crc = crc32_combine(self.crc, crc, size)
        _write_all(self.f, pieces)
        self.pos += size
        self._start_writeback()

    def _start_writeback(self) -> None:
        if self._writeback is not None and self.pos - self._writeback_from >= _WRITEBACK_BYTES:
            self._writeback(
                self.f.fileno(), self._writeback_from, self.pos - self._writeback_from, _SYNC_FILE_RANGE_WRITE
            )
            self._writeback_from = self.pos

    def copy_prefix(
        self, src: BinaryIO, end: int, drop_source: bool = False, stop: Callable[[], bool] | None = None
    ) -> None:
        """Copy src[0:end] in the kernel (copy_file_range); the bytes are not read, so the CRC
        is not tracked (a file without a data-section CRC).

        `drop_source`: drop the source's cached pages as they are copied (a file about to
        be replaced; freeing it later is then quicker). `stop`: asked between 32 MB pieces;
        True ends the copy early with InterruptedError."""
        if self.pos != 0 or self.track_crc:
            raise ValueError("copy_prefix must come first, into a file that tracks no CRC")
        self.f.flush()
        out_fd, in_fd = self.f.fileno(), src.fileno()
        done = 0
        while done < end:
            if stop is not None and stop():
                raise InterruptedError("copy stopped")
            try:
                n = os.copy_file_range(in_fd, out_fd, min(end - done, _WRITEBACK_BYTES), done, done)
            except OSError as e:
                if e.errno not in _NO_KERNEL_COPY:
                    raise  # a real write error (disk full, EIO): the caller reports it
                # no in-kernel copy between these files: a plain copy
                self.f.seek(0)
                self.f.truncate()
                self.pos = self._writeback_from = 0
                self.copy_from(src, 0, end)
                return
            if n == 0:
                raise EOFError(f"unexpected end of file at byte {done}")
            if drop_source:
                os.posix_fadvise(in_fd, done, n, os.POSIX_FADV_DONTNEED)
            done += n
            self.pos = done
            self._start_writeback()
        self.f.seek(end)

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

    def __init__(self, f: BinaryIO, data_crc: bool = True) -> None:
        """`data_crc`: compute the data-section CRC (False: DataEnd says 0, "not available")."""
        self.out = CrcFile(f, track_crc=data_crc)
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

    def add_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: Mapping[str, str] | None = None
    ) -> int:
        cid = max(self.channels, default=0) + 1
        self.channels[cid] = Channel(
            id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=dict(metadata or {})
        )
        # The channel's first chunk carries its schema and channel records, so the chunk is
        # self-contained: dropping another chunk later never orphans this channel.
        self._pending[cid] = [self.schemas[schema_id], self.channels[cid]]
        return cid

    def write_chunk(self, channel_id: int, messages: Iterable[tuple[int, int, _Piece | Sequence[_Piece]]]) -> None:
        """One uncompressed chunk of (log_time, sequence, payload) messages, and its message index.

        A payload may be a sequence of byte pieces (e.g. a protobuf prefix and the JPEG
        bytes), written as they are: the JPEG is never copied in user space.
        """
        head = encode(self._pending.pop(channel_id, []))
        pieces: list[_Piece] = [head]
        index: list[tuple[int, int]] = []
        offset = len(head)
        t_min, t_max = 1 << 64, 0
        for log_time, seq, data in messages:
            parts: Sequence[_Piece] = (data,) if isinstance(data, (bytes, bytearray, memoryview)) else data
            size = sum(len(p) for p in parts)
            index.append((log_time, offset))
            pieces.append(
                MESSAGE_HEADER.pack(Opcode.MESSAGE, MESSAGE_FIXED + size, channel_id, seq, log_time, log_time)
            )
            pieces.extend(parts)
            offset += MESSAGE_HEADER.size + size
            t_min = min(t_min, log_time)
            t_max = max(t_max, log_time)
        if not index:
            return
        records_len = offset
        # One pass over the bytes: the chunk's CRC, combined into the data-section CRC.
        crc = 0
        for piece in pieces:
            crc = crc32(piece, crc)
        header = CHUNK_HEADER.pack(
            Opcode.CHUNK, CHUNK_FIXED + records_len, t_min, t_max, records_len, crc, 0, records_len
        )
        trailer = encode([MessageIndex(channel_id=channel_id, records=index)])
        start = self.out.pos
        chunk_length = len(header) + records_len
        mi_start = start + chunk_length
        whole = crc32(trailer, crc32_combine(crc32(header), crc, records_len))
        self.out.write([header, *pieces, trailer], crc=whole)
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
        """DataEnd with the data-section CRC (or 0), the summary, summary offsets, footer and magic."""
        self.out.write(encode([DataEnd(data_section_crc=self.out.crc if self.out.track_crc else 0)]))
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
        groups: list[tuple[int, Sequence[object]]] = [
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
            offsets.append(
                SummaryOffset(group_opcode=opcode, group_start=summary_start + len(body), group_length=len(data))
            )
            body += data
        summary_offset_start = summary_start + len(body)
        body += encode(offsets)
        crc = crc32(body)
        footer_len = FOOTER.size - RECORD_PREFIX.size
        crc = crc32(FOOTER_CRC_PREFIX.pack(Opcode.FOOTER, footer_len, summary_start, summary_offset_start), crc)
        self.out.write(bytes(body))
        self.out.write(
            encode([Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)])
        )
        self.out.write(MAGIC)
