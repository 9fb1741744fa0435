"""Test helper: a real episode MCAP whose `mcapprog.episode` metadata is changed (forged)."""

from __future__ import annotations

import shutil
from pathlib import Path

from mcaptools import contract
from mcaptools.episode.reader import EpisodeReader
from mcaptools.episode.rewrite import replace_channels


def forged_copy(src: Path, dst: Path, **fields: str) -> Path:
    """Copy `src` to `dst` and overwrite metadata fields with the given raw strings."""
    shutil.copy(src, dst)
    with EpisodeReader(dst) as r:
        meta = r.metadata(contract.EPISODE_METADATA) or {}
    meta.update(fields)
    replace_channels(dst, drop_topics=[], drop_metadata=[], metadata={contract.EPISODE_METADATA: meta})
    return dst
