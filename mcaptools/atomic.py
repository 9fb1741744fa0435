"""Atomic file replacement: write a temp file beside the target, fsync, rename, fsync the folder."""

from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from mcaptools.errors import McapprogError

TMP_PREFIX = ".mcapprog-tmp-"

# Temp files this process has open: a worker told to stop (signal) removes them before it exits.
LIVE_TEMPS: set[Path] = set()


def remove_live_temps() -> None:
    """Remove every temp file this process is still writing (called on the way out)."""
    for tmp in list(LIVE_TEMPS):
        with contextlib.suppress(OSError):
            tmp.unlink()
    LIVE_TEMPS.clear()


def temp_path_for(target: Path) -> Path:
    """A hidden temp name in the target's folder (same filesystem, so rename is atomic)."""
    return target.with_name(f"{TMP_PREFIX}{os.getpid()}-{target.name}")


def safe_file_name(text: str, max_len: int = 120) -> str:
    """A data-derived name made safe as one file name: no separators, no leading dot."""
    name = re.sub(r"[^A-Za-z0-9_.\-]", "_", text).lstrip(".")[:max_len]
    return name or "_"


def path_inside(folder: Path, name: str) -> Path:
    """folder/name, checked to resolve inside `folder` (ValueError otherwise)."""
    target = folder / name
    if target.resolve().parent != folder.resolve():
        raise ValueError(f"{name!r} would be written outside {folder}")
    return target


def check_output_file(path: Path, what: str, error: type[McapprogError]) -> None:
    """Before any work: `path` can be written as a file (its folder exists; it is no folder)."""
    if path.is_dir():
        raise error(path, f"{what} path is a folder, not a file")
    if not path.parent.is_dir():
        raise error(path, f"{what} folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise error(path, f"{what} folder {path.parent} is not writable")


def check_output_dir(path: Path, what: str, error: type[McapprogError]) -> None:
    """Before any work: `path` is a folder or can be made one (nothing in the way)."""
    if path.exists() and not path.is_dir():
        raise error(path, f"{what} path exists and is not a folder")
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise error(path, f"{what} path runs through {probe}, which is not a folder")
    if not os.access(probe, os.W_OK):
        raise error(path, f"{what} folder {probe} is not writable")


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class AtomicFile:
    """A temp file beside `target`: `commit` fsyncs it and renames it over the target,
    `abort` removes it. The old file at `target`, if any, stays untouched until the rename,
    and its permission bits carry over to the new one.

    `follow_symlinks`: a target that is a symlink has the file it points to replaced (the
    link stays); otherwise the link itself is replaced by the new file."""

    def __init__(self, target: Path, *, follow_symlinks: bool = False) -> None:
        target = Path(target)
        if follow_symlinks and target.is_symlink():
            target = Path(os.path.realpath(target))
        self.target = target
        self.tmp = temp_path_for(self.target)
        # readable too: rewrite reads back what it wrote for its checkpoints
        self.file: BinaryIO = open(self.tmp, "w+b")
        LIVE_TEMPS.add(self.tmp)

    def commit(self) -> None:
        self.file.flush()
        fd = self.file.fileno()
        try:
            mode = stat.S_IMODE(os.stat(self.target).st_mode)
        except OSError:
            mode = None
        if mode is not None:
            os.fchmod(fd, mode)
        os.fsync(fd)
        self.file.close()
        os.replace(self.tmp, self.target)
        LIVE_TEMPS.discard(self.tmp)
        fsync_dir(self.target.parent)

    def abort(self) -> None:
        """Close and remove the temp file; the removal happens even if closing fails (a full
        disk fails the flush that close does)."""
        try:
            self.file.close()
        except OSError:
            pass
        finally:
            with contextlib.suppress(FileNotFoundError):
                self.tmp.unlink()
            LIVE_TEMPS.discard(self.tmp)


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


def current_umask() -> int:
    """The process umask, read without changing it (/proc/self/status on Linux; elsewhere set
    and restored at once)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def honour_umask(root: Path) -> None:
    """Give every file under `root` the mode a plain `open()` would have given it (0o666 & ~umask):
    files written through `tempfile` (e.g. lerobot's encoded videos) are 0600, unreadable by the
    group on a shared cluster."""
    mode = 0o666 & ~current_umask()
    for p in root.rglob("*"):
        if p.is_file() and not p.is_symlink():
            os.chmod(p, mode)


def remove_stale_temp_dirs(folder: Path, name: str) -> None:
    """Remove the temp folders `.mcapprog-tmp-PID-<name>` (a dataset being built, see
    LeRobotWriter) that killed runs left in `folder`: only that exact naming, only real folders
    (never through a link), only where process PID no longer runs."""
    for p in folder.glob(f"{glob.escape(TMP_PREFIX)}*-{glob.escape(name)}"):
        pid = p.name[len(TMP_PREFIX) :].partition("-")[0]
        if pid.isdigit() and p.name == f"{TMP_PREFIX}{pid}-{name}" and p.is_dir() and not p.is_symlink():
            if int(pid) == os.getpid() or not _writer_alive(p):
                shutil.rmtree(p, ignore_errors=True)
