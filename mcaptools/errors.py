"""Error hierarchy. Each layer wraps lower errors into its own; the CLI prints `str(err)` on one line.

`user_errors` is the one place an error becomes what the user sees: `error: <file>: <cause>` on
stderr and the error's exit code (1), no traceback. The progress model's `ModelError` lives in
`progress_model.errors` and derives from `McapprogError` like every other layer's error.
"""

from __future__ import annotations

import functools
import re
import sys
from collections.abc import Callable
from pathlib import Path

# The longest path and cause an error line shows: a path or value from a file can be any size
# (a 100 MB path in a split file was echoed whole); the middle of a longer one is cut out.
MAX_PATH_CHARS = 300
MAX_CAUSE_CHARS = 600


def clip(text: str, limit: int) -> str:
    """`text`, or its head and tail around a marker saying how much was cut when longer than
    `limit`; characters UTF-8 cannot encode (a lone surrogate from a JSON file, a file name's
    undecodable bytes) as backslash escapes, so that any stream takes the line."""
    if len(text) > limit:
        head, tail = limit * 2 // 3, limit // 4
        text = f"{text[:head]}…[{len(text) - head - tail} chars cut]…{text[-tail:]}"
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


class McapprogError(Exception):
    """Base of every error mcapprog reports to a user: one line naming the file and the cause,
    each clipped to a readable length (`clip`)."""

    exit_code = 1
    quiet = False  # True: exit with exit_code, print nothing

    def __init__(self, path: str | Path | None, cause: str) -> None:
        # one line, whatever a lower layer's message held (a path may hold a newline too)
        self.path = (
            clip(str(path).replace("\n", "\\n").replace("\r", "\\r"), MAX_PATH_CHARS) if path is not None else None
        )
        self.cause = clip(" ".join(part.strip() for part in str(cause).splitlines() if part.strip()), MAX_CAUSE_CHARS)
        super().__init__(f"{self.path}: {self.cause}" if self.path else self.cause)


class SourceError(McapprogError):
    """A source recording (HDF5 file or LeRobot dataset) is unreadable or inconsistent."""


class EpisodeError(McapprogError):
    """An MCAP file is not a (complete) mcapprog episode, or lacks what was asked of it."""


class ConvertError(McapprogError):
    """Writing an episode failed (output folder, disk, …)."""


class RulesError(McapprogError):
    """A rules or overrides file is invalid, or does not apply to an episode."""


class AnnotateError(McapprogError):
    """Annotating an episode failed."""


class ExportError(McapprogError):
    """Exporting to another tool's format failed (mismatched or missing episodes, bad target)."""


class OptionError(McapprogError):
    """A command-line option has a bad value (no file involved: `error: bad --workers 0: at least 1`)."""


class StdoutError(McapprogError):
    """The command's output cannot be written to stdout (a full disk, /dev/full, a closed pipe)."""


class StdoutClosed(StdoutError):
    """The reader of stdout went away (`mcapprog rules show cabinet | head`): no message, the
    exit code of a process that SIGPIPE ended, as other command-line tools do."""

    exit_code = 141
    quiet = True


class Interrupted(McapprogError):
    """The user interrupted a batch (Ctrl-C); what finished is kept."""

    exit_code = 130


_WORKER_ERROR = re.compile(r"Caught (\w+) in DataLoader worker process \d+\.")


def _error_types(cls: type[McapprogError] = McapprogError) -> set[str]:
    return {cls.__name__}.union(*(_error_types(c) for c in cls.__subclasses__()))


def worker_error(e: BaseException) -> McapprogError | None:
    """The mcapprog error a DataLoader worker process raised, from the RuntimeError torch raises
    for it in the main process (torch.utils._utils.ExceptionWrapper.reraise builds the error
    again from one message, which ours, taking (path, cause), refuse): its first line names the
    class, its last line is `module.Class: path: cause`. None for anything else."""
    text = str(e).strip() if isinstance(e, RuntimeError) else ""
    m = _WORKER_ERROR.match(text)
    if m is None or m.group(1) not in _error_types():
        return None
    _, found, message = text.splitlines()[-1].partition(f"{m.group(1)}: ")
    return McapprogError(None, message) if found else None


def user_errors[**P, R](fn: Callable[P, R]) -> Callable[P, R]:
    """Run a CLI command; an mcapprog error (also one from a DataLoader worker process) becomes
    one stderr line and its exit code."""

    @functools.wraps(fn)
    def command(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except McapprogError as e:
            if not e.quiet:
                print(f"error: {e}", file=sys.stderr)
            raise SystemExit(e.exit_code) from None
        except RuntimeError as e:
            err = worker_error(e)
            if err is None:
                raise
            print(f"error: {err}", file=sys.stderr)
            raise SystemExit(err.exit_code) from None

    return command
