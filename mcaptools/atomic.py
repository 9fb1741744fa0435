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


class AtomicFile:
    """A temp file beside `target`: `commit` fsyncs it and renames it over the target,
    `abort` removes it. The old file at `target`, if any, stays untouched until the rename."""

    def __init__(self, target: Path) -> None:
        self.target = Path(target)
        self.tmp = temp_path_for(self.target)
        # readable too: rewrite reads back what it wrote for its checkpoints
        self.file: BinaryIO = open(self.tmp, "w+b")

    def commit(self) -> None:
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp, self.target)
        fsync_dir(self.target.parent)

    def abort(self) -> None:
        self.file.close()
        with contextlib.suppress(FileNotFoundError):
            self.tmp.unlink()


@contextlib.contextmanager
def atomic_write(target: Path) -> Iterator[BinaryIO]:
    """Yield a binary file; on success it replaces `target` atomically, on any error it is removed."""
    f = AtomicFile(target)
    try:
        yield f.file
        f.commit()
    except BaseException:
        f.abort()
        raise


def _writer_alive(tmp: Path) -> bool:
    """Whether the process named in a temp file's name (see temp_path_for) still runs."""
    pid = tmp.name[len(TMP_PREFIX) :].partition("-")[0]
    if not pid.isdigit() or int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_temps(folder: Path) -> None:
    """Remove temp files that killed earlier runs left behind in `folder` (not those of a
    process still running: another mcapprog may be writing beside this one)."""
    if folder.is_dir():
        for p in folder.glob(f"{TMP_PREFIX}*"):
            if not _writer_alive(p):
                with contextlib.suppress(OSError):
                    p.unlink()
