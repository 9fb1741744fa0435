"""The ICC profile's size that docs/contract.md and the colour module state is the one convert writes."""

from __future__ import annotations

import re
import struct
from pathlib import Path

from conftest import REPO

from mcaptools.episode import colour
from mcaptools.episode.reader import EpisodeReader


def test_stated_sizes_are_the_written_ones(converted_hdf5: Path) -> None:
    with EpisodeReader(converted_hdf5 / "episode_0.mcap") as r:
        jpeg = bytes(r.jpeg("cam_high", 0))
    at = jpeg.index(b"\xff\xe2")  # the APP2 segment convert added
    segment = 2 + struct.unpack(">H", jpeg[at + 2 : at + 4])[0]
    assert jpeg[at + 4 : at + 18] == b"ICC_PROFILE\0\x01\x01"
    profile = segment - 18  # marker, length, "ICC_PROFILE\0", sequence number and count
    assert profile == len(colour.swapped_srgb_profile())
    doc = (REPO / "docs" / "contract.md").read_text()
    assert f"an ICC profile ({profile} bytes; {segment} with the segment header)" in doc
    assert f"+{segment} bytes a frame" in doc
    assert f"({profile} bytes)" in (colour.swapped_srgb_profile.__doc__ or "")
    stated = {int(n) for n in re.findall(r"ICC profile \((\d+) bytes", doc)}
    assert stated == {profile}
