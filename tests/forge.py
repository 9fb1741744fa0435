"""Test helper: a real episode MCAP whose `mcapprog.episode` metadata is changed (forged)."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from mcaptools import contract
from mcaptools.episode.reader import EpisodeReader
from mcaptools.episode.rewrite import NewChannel, replace_channels


def forged_copy(src: Path, dst: Path, **fields: str) -> Path:
    """Copy `src` to `dst` and overwrite metadata fields with the given raw strings."""
    shutil.copy(src, dst)
    with EpisodeReader(dst) as r:
        meta = r.metadata(contract.EPISODE_METADATA) or {}
    meta.update(fields)
    replace_channels(dst, drop_topics=[], drop_metadata=[], metadata={contract.EPISODE_METADATA: meta})
    return dst


def replaced_topic(src: Path, dst: Path, topic: str, edit: Callable[[list[bytes]], list[bytes]]) -> Path:
    """Copy `src` to `dst` with the payloads of `topic` replaced by `edit(payloads)` (same schema,
    channel and log times): an episode another tool, or damage, could have written."""
    from mcap.reader import make_reader

    shutil.copy(src, dst)
    with open(dst, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channel = next(c for c in summary.channels.values() if c.topic == topic)
        schema = summary.schemas[channel.schema_id]
        messages = [(m.log_time, m.data) for _, _, m in reader.iter_messages(topics=[topic])]
    payloads = edit([d for _, d in messages])
    new = NewChannel(
        topic,
        schema.name,
        schema.encoding,
        schema.data,
        channel.message_encoding,
        [(t, d) for (t, _), d in zip(messages, payloads)],
    )
    replace_channels(dst, drop_topics=[], drop_metadata=[], channels=[new])
    return dst
