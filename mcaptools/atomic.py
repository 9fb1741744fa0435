"""Atomic file replacement: write a temp file beside the target, fsync, rename, fsync the folder."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

TMP_PREFIX = ".mcapprog-tmp-"


def temp_path_for(target: Path) -> Path:
    """A hidden temp name in the target's folder (same filesystem, so rename is atomic)."""
    return target.with_name(f"{TMP_PREFIX}{os.getpid()}-{target.name}")


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(target: Path) -> Iterator[BinaryIO]:
    """Yield a binary file; on success it replaces `target` atomically, on any error it is removed.

    The old file at `target`, if any, stays untouched until the final rename.
    """
    target = Path(target)
    tmp = temp_path_for(target)
    f = open(tmp, "w+b")  # readable too: rewrite reads back what it wrote for its checkpoints
    try:
        yield f
        f.flush()
        os.fsync(f.fileno())
        f.close()
        os.replace(tmp, target)
        fsync_dir(target.parent)
    except BaseException:
        f.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def remove_stale_temps(folder: Path) -> None:
    """Remove temp files a killed earlier run left behind in `folder`."""
    if folder.is_dir():
        for p in folder.glob(f"{TMP_PREFIX}*"):
            with contextlib.suppress(OSError):
                p.unlink()
