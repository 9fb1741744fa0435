"""The size an encoded image declares in its header, read before decoding it.

cv2 has no header-only API, and `cv2.imdecode` allocates whatever a header declares (a JPEG
claiming 65000×65000 took 2.3 GB), so every decode of a frame from a file checks the declared
size against the size the episode or dataset declares first. A JPEG's size is in its SOF
segment (ITU T.81 B.2.2), a PNG's in IHDR (always the first chunk).
"""

from __future__ import annotations

import struct

# SOF0-3, 5-7, 9-11, 13-15: every start-of-frame marker (0xC4 DHT, 0xC8 JPG, 0xCC DAC are not)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_PNG = b"\x89PNG\r\n\x1a\n"


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) a JPEG or PNG declares; None when it is neither or its header is broken."""
    if data[:8] == _PNG and data[12:16] == b"IHDR" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return h, w
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before it
            return None
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _SOF:
            if length < 7 or i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return h, w
        i += 2 + length
    return None


def size_mismatch(data: bytes, expected_hw: tuple[int, int]) -> str | None:
    """Why `data` must not be decoded as a frame of size `expected_hw` (height, width), or None
    (a phrase to follow the frame's name: "cam_high frame 3 declares …")."""
    hw = declared_size(data)
    if hw is None:
        return "is undecodable: not a JPEG or PNG image (no readable size in its header)"
    if tuple(hw) != tuple(expected_hw):
        return f"declares {hw[1]}×{hw[0]} in its header; the images are {expected_hw[1]}×{expected_hw[0]} (not decoded)"
    return None
