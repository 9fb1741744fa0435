"""Time-ordered chunks vs per-topic chunks for joint-only reads (issue 11, item 5).

Run: .venv/bin/python bench/bench_time_order.py EPISODE.mcap
Writes two copies of the episode beside a temp dir: time-ordered with mixed chunks of 64 frames
(every topic, messages in log-time order: `mcap doctor` clean), and the file as mcapprog writes it
(per-topic chunks). For each it measures reading /joint_states only, warm and cold (pages dropped
with posix_fadvise): mcap's own reader (whole chunks) and a message-index reader (one pread per
message, as EpisodeReader does for frames). Prints seconds and bytes read.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcaptools import contract  # noqa: E402
from mcaptools.episode.reader import EpisodeReader  # noqa: E402


def time_ordered_copy(src: Path, dst: Path, frames_per_chunk: int = 64) -> None:
    with open(src, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = sorted(r.iter_messages(log_time_order=False), key=lambda m: (m[2].log_time, m[1].id))
        with open(dst, "wb") as out:
            w = Writer(out, chunk_size=1 << 40, compression=CompressionType.NONE)
            w.start()
            sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
            cid = {
                c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id], dict(c.metadata))
                for c in summary.channels.values()
            }
            last = None
            for _schema, ch, m in msgs:
                frame = (m.log_time - msgs[0][2].log_time) // contract.FRAME_NS
                if last is not None and frame // frames_per_chunk != last // frames_per_chunk:
                    w.flush()  # ends the chunk: one chunk per 64-frame block of every topic
                last = frame
                w.add_message(cid[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
            for rec in r.iter_metadata():
                w.add_metadata(rec.name, dict(rec.metadata))
            w.finish()


def out_of_order(path: Path) -> int:
    """Messages whose log time is below an earlier one in file order (what `mcap doctor` warns on)."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    n, hi = 0, 0
    with open(path, "rb") as f:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            if isinstance(rec, Message):
                n += rec.log_time < hi
                hi = max(hi, rec.log_time)
    return n


def drop(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    os.close(fd)


def read_mcap(path: Path) -> tuple[float, int]:
    t = time.perf_counter()
    with open(path, "rb") as f:
        r = make_reader(f)
        n = sum(1 for _ in r.iter_messages(topics=[contract.JOINT_STATES_TOPIC]))
    return time.perf_counter() - t, n


def read_indexed(path: Path) -> tuple[float, int]:
    t = time.perf_counter()
    r = EpisodeReader(path)
    _, offsets = r.message_offsets(contract.JOINT_STATES_TOPIC)
    for o in offsets:
        r._message_data(int(o))
    r.close()
    return time.perf_counter() - t, r.bytes_read


def read_chunks(path: Path) -> tuple[float, int]:
    t = time.perf_counter()
    r = EpisodeReader(path)
    r.iter_topic(contract.JOINT_STATES_TOPIC)
    return time.perf_counter() - t, r.bytes_read


def main() -> None:
    src = Path(sys.argv[1])
    with tempfile.TemporaryDirectory(dir=src.parent) as d:
        ordered = Path(d) / "time_ordered.mcap"
        time_ordered_copy(src, ordered)
        for name, p in (("per-topic (mcapprog)", src), ("time-ordered, 64-frame mixed chunks", ordered)):
            print(f"== {name}: {p.stat().st_size / 1e6:.1f} MB, out-of-order messages {out_of_order(p)}")
            for label, fn in (
                ("mcap reader, topics=[joints]", read_mcap),
                ("whole chunks holding joints", read_chunks),
                ("message index, pread per message", read_indexed),
            ):
                for state in ("cold", "warm"):
                    if state == "cold":
                        drop(p)
                    else:
                        fn(p)
                    secs, what = fn(p)
                    print(
                        f"  {label:36s} {state}: {secs * 1e3:8.1f} ms  ({what if 'mcap' in label else f'{what / 1e6:.2f} MB read'})"
                    )


if __name__ == "__main__":
    main()
