"""Summaries of mcapprog episode files, for `mcapprog inspect`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mcaptools import contract
from mcaptools.contract import mcap_files_under
from mcaptools.episode.reader import EpisodeReader
from mcaptools.errors import EpisodeError


def episode_files(path: Path) -> list[Path]:
    """An MCAP file, or every *.mcap under a folder (sorted)."""
    if path.is_dir():
        files = mcap_files_under(path)
        if not files:
            raise EpisodeError(path, "no .mcap files under this folder")
        return files
    if not path.exists():
        raise EpisodeError(path, "no such file or folder")
    return [path]


def describe(path: Path) -> dict[str, Any]:
    """Topics, schemas, counts, duration, metadata, derived signals and annotation status."""
    r = EpisodeReader(path)
    try:
        s = r.summary
        counts = s.statistics.channel_message_counts if s.statistics else {}
        topics = [
            {
                "topic": ch.topic,
                "schema": s.schemas[ch.schema_id].name if ch.schema_id in s.schemas else "",
                "encoding": ch.message_encoding,
                "messages": int(counts.get(cid, 0)),
            }
            for cid, ch in sorted(s.channels.items(), key=lambda kv: kv[1].topic)
        ]
        stats = s.statistics
        duration = (stats.message_end_time - stats.message_start_time) / 1e9 if stats else 0.0
        seg = r.segment
        annotation: dict[str, Any] = {"annotated": seg is not None}
        if seg is not None:
            annotation.update(seg.to_json())
        prediction = r.metadata(contract.PREDICTION_METADATA)
        return {
            "file": str(path),
            "bytes": path.stat().st_size,
            "duration_s": round(duration, 3),
            "topics": topics,
            "metadata": r.info.to_metadata(),
            "derived": dict(r.info.derived),
            "absent": list(r.info.absent),
            "annotation": annotation,
            "prediction": prediction or {},
        }
    finally:
        r.close()
