"""The one multiprocessing start-method policy of mcapprog (convert, sample, DataLoader workers)."""

from __future__ import annotations

import multiprocessing
import sys
import threading
from collections.abc import Sequence
from multiprocessing.context import BaseContext

# Native thread pools that can leave a lock held in a forked child (seen: DataLoader-style
# deadlocks in a test process that had run torch).
_FORK_UNSAFE_MODULES = ("torch", "cv2")


def worker_context(preload: Sequence[str]) -> BaseContext:
    """fork when safe (workers inherit the imports and start in milliseconds); forkserver, with
    `preload` imported once in the server, when other threads run or torch / cv2 are loaded.
    The forkserver is a fresh process that never ran them, so forking from it is safe."""
    risky = threading.active_count() > 1 or any(m in sys.modules for m in _FORK_UNSAFE_MODULES)
    if not risky:
        return multiprocessing.get_context("fork")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    return ctx
