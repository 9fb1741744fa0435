"""Override files: hand-set boundaries for the episodes where the rules get it wrong.

`rules/<stem>.overrides.toml` sits beside `rules/<stem>.toml` (see
overrides_path_for). Each `[[episode]]` entry names one episode (by its source
episode index or its MCAP file name), sets its start and/or end, and says why.
An overridden side wins over the rule; a side not overridden comes from the rule.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcaptools.contract import FPS, MAX_FRAMES
from mcaptools.errors import RulesError

from .language import IDENTIFIER, content_hash, read_toml, seconds_to_frames, short_int, suggest, type_name

TOP_KEYS: tuple[str, ...] = ("task", "description", "episode")
ENTRY_KEYS: tuple[str, ...] = (
    "episode",
    "file",
    "start_frame",
    "start_s",
    "end_frame",
    "end_s",
    "reason",
)

MAX_EPISODE = 10**12  # as EpisodeInfo.validate accepts

EpisodeKey = int | str  # source episode index, or an MCAP file name


@dataclass(frozen=True)
class Override:
    """One [[episode]] entry: the boundaries it sets (frames) and why."""

    path: Path  # the overrides file
    place: str  # e.g. "episode[2]"
    episode: int | None  # source episode index (EpisodeInfo.source_episode) …
    file: str | None  # … or the MCAP file name (compared by base name)
    start_frame: int | None
    end_frame: int | None
    reason: str
    start_spec: str = ""  # as written, for messages: "start_s = 2.5 (frame 125)"
    end_spec: str = ""

    @property
    def key(self) -> EpisodeKey:
        """What the entry is matched on: the episode index, else the file's base name."""
        return self.episode if self.episode is not None else Path(self.file or "").name

    @property
    def label(self) -> str:
        return f"episode {self.episode}" if self.episode is not None else f"file '{self.file}'"

    @property
    def source(self) -> str:
        """Provenance string for the Segment sides it sets."""
        return f"override: {self.reason}"

    def matches(self, source_episode: int | None = None, file: str | Path | None = None) -> bool:
        if self.episode is not None:
            return source_episode is not None and source_episode == self.episode
        return file is not None and Path(file).name == self.key


@dataclass(frozen=True)
class Overrides:
    """A validated overrides file."""

    path: Path
    task: str
    entries: tuple[Override, ...]
    content_hash: str
    description: str = ""

    def for_episode(self, source_episode: int | None = None, file: str | Path | None = None) -> Override | None:
        """The entry for an episode (by source episode index or MCAP file), or None."""
        for entry in self.entries:
            if entry.matches(source_episode, file):
                return entry
        return None

    def check_unambiguous(self, episodes: Iterable[tuple[int, str | Path]]) -> None:
        """RulesError when two entries name one episode of the batch (one by its index, one by
        its file name): the second would otherwise be silently ignored."""
        for source_episode, file in episodes:
            hits = [e for e in self.entries if e.matches(source_episode, file)]
            if len(hits) > 1:
                a, b = hits[0], hits[1]
                raise RulesError(
                    self.path,
                    f"{a.place} ({a.label}) and {b.place} ({b.label}) both override {Path(file).name} "
                    f"(source episode {source_episode}); keep one",
                )

    def check_task(self, task: str) -> None:
        """RulesError when the file is for another task than the rules it is used with."""
        if task != self.task:
            raise RulesError(self.path, f"task: overrides are for task '{self.task}' but the rules are for '{task}'")

    def validate_against(self, episodes: Mapping[EpisodeKey, int]) -> None:
        """Check every entry against the batch: `episodes` maps each episode's source index
        and/or MCAP file name to its frame count (see batch_index)."""
        known: dict[EpisodeKey, int] = {(Path(k).name if isinstance(k, str) else k): v for k, v in episodes.items()}
        for entry in self.entries:
            if entry.key not in known:
                raise RulesError(
                    self.path,
                    f"{entry.place}: {entry.label} is not in this batch ({_describe_batch(known)})",
                )
            check_inside(entry, known[entry.key])


def batch_index(episodes: Iterable[tuple[int, str | Path, int]]) -> dict[EpisodeKey, int]:
    """{source episode index: frames, file name: frames} from (source_episode, file, frame_count)."""
    out: dict[EpisodeKey, int] = {}
    for source_episode, file, frame_count in episodes:
        out[source_episode] = frame_count
        out[Path(file).name] = frame_count
    return out


def overrides_path_for(rules_path: str | Path) -> Path:
    """Conventional overrides file for a rules file: rules/cabinet.toml → rules/cabinet.overrides.toml."""
    rules_path = Path(rules_path)
    return rules_path.with_name(f"{rules_path.stem}.overrides.toml")


def _describe_batch(known: Mapping[EpisodeKey, int]) -> str:
    indices = sorted(k for k in known if isinstance(k, int))
    files = sorted(k for k in known if isinstance(k, str))
    parts = []
    if indices:
        shown = ", ".join(str(i) for i in indices[:10]) + (", …" if len(indices) > 10 else "")
        parts.append(f"episodes {shown}")
    if files:
        shown = ", ".join(files[:5]) + (", …" if len(files) > 5 else "")
        parts.append(f"files {shown}")
    return "; ".join(parts) if parts else "the batch is empty"


def check_inside(entry: Override, frame_count: int) -> None:
    for frame, spec in ((entry.start_frame, entry.start_spec), (entry.end_frame, entry.end_spec)):
        if frame is not None and frame >= frame_count:
            key = spec.split(" ", 1)[0]
            raise RulesError(
                entry.path,
                f"{entry.place}.{key}: {spec} is outside the recording of {entry.label} "
                f"({frame_count} frames, last frame {frame_count - 1})",
            )


class _Parser:
    def __init__(self, path: Path) -> None:
        self.path = path

    def err(self, place: str, cause: str) -> RulesError:
        return RulesError(self.path, f"{place}: {cause}")

    def overrides(self, doc: dict[str, Any], data: bytes) -> Overrides:
        for key in doc:
            if key not in TOP_KEYS:
                raise self.err("top level", f"unknown key '{key}'{suggest(key, TOP_KEYS)}")
        if "task" not in doc:
            raise self.err("top level", "missing 'task' (the task these overrides are for)")
        task = doc["task"]
        if not isinstance(task, str) or not IDENTIFIER.match(task):
            shown = repr(task) if isinstance(task, str) else type_name(task)
            raise self.err("task", f"must be a task identifier, got {shown}")
        description = doc.get("description", "")
        if not isinstance(description, str):
            raise self.err("description", f"must be a string, got {type_name(description)}")
        raw = doc.get("episode", [])
        if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
            raise self.err("episode", "must be an array of tables: write each entry as [[episode]]")
        entries: list[Override] = []
        seen: dict[EpisodeKey, str] = {}
        for i, table in enumerate(raw):
            entry = self.entry(table, f"episode[{i}]")
            if entry.key in seen:
                raise self.err(entry.place, f"{entry.label} already has an override at {seen[entry.key]}")
            seen[entry.key] = entry.place
            entries.append(entry)
        return Overrides(
            path=self.path,
            task=task,
            entries=tuple(entries),
            content_hash=content_hash(data),
            description=description.strip(),
        )

    def entry(self, table: dict[str, Any], place: str) -> Override:
        for key in table:
            if key not in ENTRY_KEYS:
                raise self.err(place, f"unknown key '{key}'{suggest(key, ENTRY_KEYS)}")

        episode: int | None = None
        file: str | None = None
        if "episode" in table and "file" in table:
            raise self.err(place, "give episode or file, not both")
        if "episode" in table:
            value = table["episode"]
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                shown = short_int(value) if isinstance(value, int) and not isinstance(value, bool) else type_name(value)
                raise self.err(f"{place}.episode", f"must be a source episode index ≥ 0, got {shown}")
            if value >= MAX_EPISODE:
                raise self.err(f"{place}.episode", f"episode {short_int(value)} is beyond any index (< {MAX_EPISODE})")
            episode = value
        elif "file" in table:
            value = table["file"]
            if not isinstance(value, str) or not value.strip():
                raise self.err(f"{place}.file", "must be a non-empty MCAP file name")
            file = value
        else:
            raise self.err(place, "missing 'episode' (source episode index) or 'file' (MCAP file name)")

        if "reason" not in table:
            raise self.err(place, "missing 'reason' (say why the rule is overridden)")
        reason = table["reason"]
        if not isinstance(reason, str) or not reason.strip():
            raise self.err(f"{place}.reason", "must be a non-empty string saying why")

        start, start_spec = self.boundary(table, place, "start")
        end, end_spec = self.boundary(table, place, "end")
        if start is None and end is None:
            raise self.err(place, "sets neither start nor end (start_frame / start_s / end_frame / end_s)")
        if start is not None and end is not None and end <= start:
            raise self.err(place, f"end ({end_spec}) is not after start ({start_spec})")
        return Override(
            path=self.path,
            place=place,
            episode=episode,
            file=file,
            start_frame=start,
            end_frame=end,
            reason=" ".join(reason.split()),
            start_spec=start_spec,
            end_spec=end_spec,
        )

    def boundary(self, table: dict[str, Any], place: str, side: str) -> tuple[int | None, str]:
        frame_key, seconds_key = f"{side}_frame", f"{side}_s"
        if frame_key in table and seconds_key in table:
            raise self.err(place, f"give {frame_key} or {seconds_key}, not both")
        if frame_key in table:
            value = table[frame_key]
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.err(f"{place}.{frame_key}", f"must be an integer frame, got {type_name(value)}")
            if value < 0:
                raise self.err(
                    f"{place}.{frame_key}", f"{frame_key} = {short_int(value)} is outside the recording (< 0)"
                )
            if value >= MAX_FRAMES:
                raise self.err(
                    f"{place}.{frame_key}", f"{frame_key} = {short_int(value)} is beyond any recording (< {MAX_FRAMES})"
                )
            return value, f"{frame_key} = {value}"
        if seconds_key in table:
            value = table[seconds_key]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.err(f"{place}.{seconds_key}", f"must be a number of seconds, got {type_name(value)}")
            if isinstance(value, int) and abs(value) >= MAX_FRAMES:
                raise self.err(
                    f"{place}.{seconds_key}",
                    f"{seconds_key} = {short_int(value)} is beyond any recording (< {MAX_FRAMES // FPS} s)",
                )
            if not math.isfinite(value):
                raise self.err(f"{place}.{seconds_key}", f"must be a number of seconds, got {value}")
            if value < 0:
                raise self.err(f"{place}.{seconds_key}", f"{seconds_key} = {value:g} is outside the recording (< 0)")
            if value >= MAX_FRAMES / FPS:
                raise self.err(
                    f"{place}.{seconds_key}",
                    f"{seconds_key} = {value:.6g} is beyond any recording (< {MAX_FRAMES // FPS} s)",
                )
            frame = seconds_to_frames(float(value))
            return frame, f"{seconds_key} = {value:g} (frame {frame})"
        return None, ""


def load_overrides(
    path: str | Path,
    *,
    frame_counts: Mapping[EpisodeKey, int] | None = None,
    task: str | None = None,
) -> Overrides:
    """Read and validate an overrides file.

    With `frame_counts` (source episode index and/or file name → frame count,
    see batch_index) every entry must name an episode of the batch and stay
    inside its recording; with `task` the file must be for that task.
    """
    path = Path(path)
    doc, data = read_toml(path, "overrides")
    overrides = _Parser(path).overrides(doc, data)
    if task is not None:
        overrides.check_task(task)
    if frame_counts is not None:
        overrides.validate_against(frame_counts)
    return overrides
