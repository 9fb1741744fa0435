"""Annotate episodes: rules (+ overrides) → start/end → progress channels inside each MCAP.

Each episode's rewrite begins (its kept data copying in a thread) before its signals are
read and its boundaries found; this module imports neither numpy nor the rules engine at
the top, so for the first episode the copy also overlaps their loading.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcaptools import __version__, contract
from mcaptools.atomic import atomic_write, check_output_dir, path_inside, remove_stale_temps, safe_file_name
from mcaptools.contract import EpisodeInfo, Segment, Signals
from mcaptools.episode.reader import EpisodeReader
from mcaptools.episode.rewrite import Rewrite, json_channel, progress_channel
from mcaptools.errors import AnnotateError, EpisodeError, McapprogError, RulesError
from mcaptools.inspect import episode_files
from mcaptools.rules import (
    Overrides,
    Rules,
    batch_index,
    load_overrides,
    load_rules,
    overrides_path_for,
)

ANNOTATED = "annotated"
DRY_RUN = "ok (dry run)"
FAILED = "failed"


@dataclass
class EpisodeAnnotation:
    path: Path
    episode: int | None
    status: str
    segment: Segment | None = None
    error: str = ""
    frame_count: int = 0

    @property
    def failed(self) -> bool:
        return self.status not in (ANNOTATED, DRY_RUN)

    def row(self) -> dict[str, object]:
        s = self.segment
        return {
            "file": str(self.path),
            "episode": "" if self.episode is None else self.episode,
            "status": self.status,
            "start_frame": "" if s is None else s.start_frame,
            "end_frame": "" if s is None else s.end_frame,
            "start_s": "" if s is None else round(s.start_time_s, 3),
            "end_s": "" if s is None else round(s.end_time_s, 3),
            "duration_s": "" if s is None else round(s.end_time_s - s.start_time_s, 3),
            "start_source": "" if s is None else s.start_source,
            "end_source": "" if s is None else s.end_source,
            "error": self.error,
        }


def begin_annotation(path: Path) -> Rewrite:
    """Start rewriting an episode for its annotation: the kept data is copied while the
    caller detects the boundaries; `write_annotation(..., rewrite=)` finishes it."""
    return Rewrite(path, drop_topics=contract.ANNOTATION_TOPICS, drop_metadata=[contract.ANNOTATION_METADATA])


def write_annotation(
    path: Path,
    segment: Segment,
    frame_count: int,
    provenance: dict[str, str],
    info: EpisodeInfo | None = None,
    rewrite: Rewrite | None = None,
) -> None:
    """Replace the episode's progress and segment channels and annotation metadata (atomic)."""
    if info is None:
        with EpisodeReader(path) as r:
            info = r.info
    if info.frame_count != frame_count:
        raise EpisodeError(path, f"segment for {frame_count} frames, episode has {info.frame_count}")
    values, phases = contract.progress_labels(frame_count, segment)
    channels = [
        progress_channel(contract.PROGRESS_TOPIC, values, info.start_time_ns, phases),
        json_channel(contract.SEGMENT_TOPIC, contract.SEGMENT_JSON_SCHEMA, [(info.start_time_ns, segment.to_json())]),
    ]
    metadata = {contract.ANNOTATION_METADATA: {"segment": json.dumps(segment.to_json()), **provenance}}
    if rewrite is not None:
        rewrite.commit(channels, metadata)
        return
    with begin_annotation(path) as rw:
        rw.commit(channels, metadata)


def annotate(
    src: Path | Sequence[Path],
    rules_path: Path,
    *,
    overrides_path: Path | None = None,
    dry_run: bool = False,
    keep_going: bool = False,
    plot_dir: Path | None = None,
    on_result: Callable[[EpisodeAnnotation], None] | None = None,
) -> list[EpisodeAnnotation]:
    """Annotate every episode under `src`. Rules, overrides and the output paths are validated
    before anything is written."""
    if plot_dir is not None:
        check_output_dir(plot_dir, "--plot", AnnotateError)
    rules = load_rules(rules_path)
    files = [f for p in ([src] if isinstance(src, Path) else src) for f in episode_files(Path(p))]
    readers: dict[Path, EpisodeReader] = {}
    results: list[EpisodeAnnotation] = []
    for f in files:
        try:
            readers[f] = EpisodeReader(f)
        except McapprogError as e:
            results.append(EpisodeAnnotation(f, None, FAILED, error=str(e)))
    index = batch_index((r.info.source_episode, f, r.info.frame_count) for f, r in readers.items())
    ov_path = overrides_path or overrides_path_for(rules.path)
    overrides: Overrides | None = None
    if overrides_path is not None or ov_path.is_file():
        overrides = load_overrides(ov_path, frame_counts=index, task=rules.task)
    provenance = {
        "rules": f"{rules.path.name}#{rules.content_hash}",
        "overrides": f"{overrides.path.name}#{overrides.content_hash}" if overrides else "",
        "annotator_version": __version__,
    }
    if overrides is not None:
        overrides.check_unambiguous((r.info.source_episode, f) for f, r in readers.items())
    plots: dict[Path, Path] = {}
    if plot_dir is not None:
        try:
            plot_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise AnnotateError(plot_dir, f"cannot create the plot folder: {e.strerror or e}") from e
        used: set[str] = set()
        for f, r in readers.items():
            stem = safe_file_name(f"{r.info.task}_episode_{r.info.source_episode}")
            name, n = f"{stem}.png", 1
            while name in used:  # two folders' episode 0 get two plots
                n += 1
                name = f"{stem}-{n}.png"
            used.add(name)
            plots[f] = path_inside(plot_dir, name)
    if not dry_run:
        for folder in {f.parent for f in readers}:
            remove_stale_temps(folder)
    for res in results:  # unreadable files, found while indexing
        if on_result:
            on_result(res)
    if results and not keep_going:
        return results
    for f, r in readers.items():
        res = _annotate_one(f, r, rules, overrides, provenance, dry_run, plots.get(f))
        r.close()
        results.append(res)
        if on_result:
            on_result(res)
        if res.failed and not keep_going:
            break
    return results


def _annotate_one(
    path: Path,
    r: EpisodeReader,
    rules: Rules,
    overrides: Overrides | None,
    provenance: dict[str, str],
    dry_run: bool,
    plot_path: Path | None,
) -> EpisodeAnnotation:
    info = r.info
    res = EpisodeAnnotation(path, info.source_episode, FAILED, frame_count=info.frame_count)
    try:
        if info.task != rules.task:
            raise RulesError(path, f"episode is task '{info.task}' but {rules.path.name} is for '{rules.task}'")
        with contextlib.nullcontext() if dry_run else begin_annotation(path) as rewrite:
            signals = r.signals()
            r.close()  # the rewrite then holds the last descriptor of the file it replaces
            segment = _find_segment(path, info, rules, signals, overrides, res, plot_path)
            if segment is None:
                return res
            res.segment = segment
            if rewrite is None:
                res.status = DRY_RUN
                return res
            write_annotation(path, segment, info.frame_count, provenance, info, rewrite)
        res.status = ANNOTATED
    except McapprogError as e:
        res.status = FAILED
        res.error = str(e)
    return res


def _find_segment(
    path: Path,
    info: EpisodeInfo,
    rules: Rules,
    signals: Signals,
    overrides: Overrides | None,
    res: EpisodeAnnotation,
    plot_path: Path | None,
) -> Segment | None:
    """Rules, then the episode's override; None (with res.status saying why) when there is no segment."""
    from mcaptools.rules.engine import detect, resolve

    ov = overrides.for_episode(info.source_episode, path) if overrides else None
    det = detect(rules, signals, episode=str(path), override=ov)
    segment: Segment | None = None
    if det.ok or ov is not None:
        try:
            segment = resolve(det, ov, info.frame_count, episode=str(path))
        except RulesError:
            if ov is None:
                raise
            res.status = det.status  # the override does not fix what the rule could not find
    else:
        res.status = det.status
    if plot_path is not None:
        from mcaptools.rules.plot import plot_detection

        plot_detection(
            rules, signals, det, segment, plot_path, title=f"{info.task} episode {info.source_episode} ({path.name})"
        )
    return segment


def write_report(results: Sequence[EpisodeAnnotation], path: Path) -> None:
    """The run's table as CSV (atomic)."""
    buf = io.StringIO()
    fields = list(EpisodeAnnotation(Path(), None, "").row())
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in results:
        w.writerow(r.row())
    with atomic_write(path) as f:
        f.write(buf.getvalue().encode())
