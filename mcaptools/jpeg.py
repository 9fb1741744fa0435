"""JPEG decoding through cv2, the one place mcapprog decodes a frame's bytes.

An empty payload or bytes cv2 cannot decode come back as None (the caller names the episode and
frame in its one-line error); cv2 itself raises `cv2.error` for an empty buffer. libjpeg prints
`Corrupt JPEG data: …` warnings straight to file descriptor 2 for a damaged frame it still decodes,
and neither cv2 nor libjpeg-turbo has a switch for them, so fd 2 points to /dev/null during the
call: two dup2 calls, ~2 µs against the ~1 ms a 640×480 decode takes. fd 2 is the process's:
what another thread writes to stderr inside that window (a progress bar's refresh) is lost too;
errors are printed after decoding, never inside it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import cv2
import numpy as np

_devnull: int | None = None


@contextlib.contextmanager
def _stderr_fd_silenced() -> Iterator[None]:
    global _devnull
    if _devnull is None:
        _devnull = os.open(os.devnull, os.O_WRONLY)
    saved = os.dup(2)
    os.dup2(_devnull, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def imdecode(data: bytes | memoryview, flag: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    """`cv2.imdecode` of `data` with libjpeg's warnings silenced; None where it is no image."""
    if not len(data):
        return None
    with _stderr_fd_silenced():
        try:
            return cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        except cv2.error:
            return None
