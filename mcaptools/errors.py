"""Error hierarchy. Each layer wraps lower errors into its own; the CLI prints `str(err)` on one line."""

from __future__ import annotations

from pathlib import Path


class McapprogError(Exception):
    """Base of every error mcapprog reports to a user: one line naming the file and the cause."""

    def __init__(self, path: str | Path | None, cause: str) -> None:
        # one line, whatever a lower layer's message held (a path may hold a newline too)
        self.path = str(path).replace("\n", "\\n").replace("\r", "\\r") if path is not None else None
        self.cause = " ".join(part.strip() for part in str(cause).splitlines() if part.strip())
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


class ModelError(McapprogError):
    """Training, evaluation or prediction failed (bad run dir, checkpoint, weights, data)."""


class ExportError(McapprogError):
    """Exporting to another tool's format failed (mismatched or missing episodes, bad target)."""
