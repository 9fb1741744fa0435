"""True colours in colour-managed viewers for recorded JPEGs, without touching their image data.

The Mobile ALOHA recorder hands RGB arrays to `cv2.imencode`, which takes them as BGR: the
JPEG's first colour channel holds blue's values. Rather than re-encode (lossy, ~2 ms a frame),
convert inserts one APP2 marker segment carrying an ICC profile whose red and blue primaries are
swapped (sRGB otherwise: sRGB tone curve, D50-adapted sRGB colorants). A colour-managed decoder
(Chromium, so Foxglove; browsers; lcms) maps the file's first channel to blue and shows true
colours; libjpeg, hence `cv2.imdecode`, ignores the profile and returns exactly the arrays it
returned before, so the model reads the same pixels. The entropy-coded data stays byte for byte.
Checked in Foxglove Studio 1.48 (headless Chromium): pixels within ±1 of the scene's colours.
"""

from __future__ import annotations

import struct
from functools import cache

# What a tagged channel's metadata and EpisodeInfo.color_tag say.
ICC_SWAP_TAG = "icc-swap-red-blue"

# D50-adapted sRGB colorants (ICC v4 sRGB), X Y Z.
_SRGB_RED = (0.4360747, 0.2225045, 0.0139322)
_SRGB_GREEN = (0.3850649, 0.7168786, 0.0971045)
_SRGB_BLUE = (0.1430804, 0.0606169, 0.7141733)
_D50 = (0.9642, 1.0, 0.8249)


def _s15f16(v: float) -> bytes:
    return struct.pack(">i", round(v * 65536))


def _xyz(v: tuple[float, float, float]) -> bytes:
    return b"XYZ \0\0\0\0" + b"".join(_s15f16(c) for c in v)


def _srgb_curve() -> bytes:
    """ICC parametric curve type 3: the sRGB transfer function."""
    params = (2.4, 1 / 1.055, 0.055 / 1.055, 1 / 12.92, 0.04045)
    return b"para\0\0\0\0" + struct.pack(">HH", 3, 0) + b"".join(_s15f16(p) for p in params)


def _mluc(text: str) -> bytes:
    t = text.encode("utf-16-be")
    return b"mluc\0\0\0\0" + struct.pack(">II", 1, 12) + b"enUS" + struct.pack(">II", len(t), 28) + t


@cache
def swapped_srgb_profile() -> bytes:
    """An ICC v4 display profile: sRGB with the red and blue primaries exchanged (540 bytes)."""
    curve = _srgb_curve()
    tags: list[tuple[bytes, bytes | None]] = [
        (b"desc", _mluc("sRGB with red and blue swapped (mcapprog)")),
        (b"cprt", _mluc("No copyright, use freely")),
        (b"wtpt", _xyz(_D50)),
        (b"rXYZ", _xyz(_SRGB_BLUE)),  # channel 1 holds blue's values
        (b"gXYZ", _xyz(_SRGB_GREEN)),
        (b"bXYZ", _xyz(_SRGB_RED)),
        (b"rTRC", curve),
        (b"gTRC", None),  # None: shares rTRC's data
        (b"bTRC", None),
    ]
    data_start = 128 + 4 + 12 * len(tags)
    table, body = b"", b""
    shared = (0, 0)
    for sig, data in tags:
        if data is None:
            offset, length = shared
        else:
            body += b"\0" * (-(data_start + len(body)) % 4)
            offset, length = data_start + len(body), len(data)
            body += data
            if sig == b"rTRC":
                shared = (offset, length)
        table += sig + struct.pack(">II", offset, length)
    size = data_start + len(body)
    header = (
        struct.pack(">I", size)
        + b"\0" * 4
        + bytes([4, 0x30, 0, 0])
        + b"mntrRGB XYZ "
        + b"\0" * 12
        + b"acsp"
        + b"\0" * 24
        + b"\0" * 4
        + b"".join(_s15f16(c) for c in _D50)
        + b"\0" * 48
    )
    assert len(header) == 128
    return header + struct.pack(">I", len(tags)) + table + body


@cache
def icc_segment() -> bytes:
    """The APP2 marker segment that carries the profile (one segment of one)."""
    payload = b"ICC_PROFILE\0" + bytes([1, 1]) + swapped_srgb_profile()
    return b"\xff\xe2" + struct.pack(">H", len(payload) + 2) + payload


def tag_offset(jpeg: bytes | memoryview) -> int:
    """Where the APP2 segment goes: after SOI and a JFIF/JFXX APP0 segment (which must come
    first); -1 if the data is not a JPEG or already carries an ICC profile."""
    if len(jpeg) < 4 or jpeg[0] != 0xFF or jpeg[1] != 0xD8:
        return -1
    pos = 2
    if jpeg[2] == 0xFF and jpeg[3] == 0xE0 and len(jpeg) >= 6:
        pos = 4 + (jpeg[4] << 8 | jpeg[5])
    if jpeg[pos : pos + 2] == b"\xff\xe2" and bytes(jpeg[pos + 4 : pos + 16]) == b"ICC_PROFILE\0":
        return -1
    return pos


def untag(jpeg: bytes) -> bytes:
    """The JPEG as recorded: mcapprog's ICC segment taken out again (other data unchanged)."""
    seg = icc_segment()
    k = jpeg.find(seg, 2, 2 + 64 + len(seg))
    return jpeg if k < 0 else jpeg[:k] + jpeg[k + len(seg) :]
