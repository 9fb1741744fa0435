"""Error hierarchy. Each layer wraps lower errors into its own; the CLI prints `str(err)` on one line."""

from __future__ import annotations

from pathlib import Path


class McapprogError(Exception):
    """Base of every error mcapprog reports to a user: one line naming the file and the cause."""

    def __init__(self, path: str | Path | None, cause: str) -> None:
        self.path = str(path) if path is not None else None
        self.cause = cause
        super().__init__(f"{self.path}: {cause}" if self.path else cause)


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
