"""The size an encoded image declares in its header, read before decoding it.

cv2 has no header-only API, and `cv2.imdecode` allocates whatever a header declares (a JPEG
claiming 65000×65000 took 2.3 GB), so every decode of a frame from a file checks the declared
size against the size the episode or dataset declares first. A JPEG's size is in its SOF
segment (ITU T.81 B.2.2), a PNG's in IHDR (always the first chunk).
"""

from __future__ import annotations

import struct

from mcaptools.sources import jpeg_frame_header

_PNG = b"\x89PNG\r\n\x1a\n"


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) a JPEG or PNG declares; None when it is neither or its header is broken."""
    if data[:8] == _PNG and data[12:16] == b"IHDR" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return h, w
    head = jpeg_frame_header(data) if data[:2] == b"\xff\xd8" else None
    return None if head is None else (head[1], head[2])


def size_mismatch(data: bytes, expected_hw: tuple[int, int]) -> str | None:
    """Why `data` must not be decoded as a frame of size `expected_hw` (height, width), or None
    (a phrase to follow the frame's name: "cam_high frame 3 declares …")."""
    if not len(data):
        return "is an empty JPEG payload (0 bytes)"
    hw = declared_size(data)
    if hw is None:
        return "is undecodable: not a JPEG or PNG image (no readable size in its header)"
    if tuple(hw) != tuple(expected_hw):
        return f"declares {hw[1]}×{hw[0]} in its header; the images are {expected_hw[1]}×{expected_hw[0]} (not decoded)"
    return None
