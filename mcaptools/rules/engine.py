"""Evaluate rules on an episode's Signals → start/end frames, plus traces for plotting.

Pure numpy, no I/O. Per side: evaluate the condition tree on every frame, bridge
short false gaps (gap_frames), drop true runs shorter than the hold, then pick
the crossing named by `at` and add the offset (clamped into the recording).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from mcaptools.contract import BASE_FIELDS, FPS, N_JOINTS, Segment, Signals
from mcaptools.errors import RulesError

from .language import AllOf, Condition, Leaf, Not, Rules, Side
from .overrides import Override, check_inside, overrides_path_for

STATUS_OK: Final = "ok"
STATUS_NO_START: Final = "no start found"
STATUS_NO_END: Final = "no end found"
STATUS_END_NOT_AFTER_START: Final = "end not after start"
STATUSES: tuple[str, ...] = (STATUS_OK, STATUS_NO_START, STATUS_NO_END, STATUS_END_NOT_AFTER_START)

BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]

_COMPARE: dict[str, Callable[[FloatArray, float], BoolArray]] = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
}


@dataclass(frozen=True)
class LeafTrace:
    """One leaf condition evaluated on an episode."""

    leaf: Leaf
    values: FloatArray  # (T, k): the compared series after smoothing and abs; column i ↔ leaf.series[i]
    holds: BoolArray  # (T,): the comparison after reduce over the k series


@dataclass(frozen=True)
class SideTrace:
    """One side ([start] or [end]) evaluated on an episode."""

    side: Side
    condition: BoolArray  # (T,): the whole condition tree, frame by frame
    held: BoolArray  # (T,): after gap bridging and the hold (the runs that count)
    leaves: tuple[LeafTrace, ...]
    crossing: int | None  # the crossing `at` picked, before offset_s
    frame: int | None  # the boundary: crossing + offset, clamped; None when not found
    skipped: bool = False  # not evaluated because an override sets this side


@dataclass(frozen=True)
class Detection:
    """What the rules found on one episode."""

    rules: Rules
    frame_count: int
    start_frame: int | None
    end_frame: int | None
    status: str  # one of STATUSES
    start: SideTrace
    end: SideTrace

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    @property
    def start_source(self) -> str:
        return self.rules.source("start")

    @property
    def end_source(self) -> str:
        return self.rules.source("end")

    def side(self, name: str) -> SideTrace:
        if name not in ("start", "end"):
            raise ValueError(f"side must be 'start' or 'end', not {name!r}")
        return self.start if name == "start" else self.end


# --- run arithmetic -----------------------------------------------------------


def runs(mask: BoolArray) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(starts, ends) of the true runs of a 1-D mask; ends are exclusive."""
    padded = np.zeros(mask.shape[0] + 2, dtype=np.int8)
    padded[1:-1] = mask
    edges = np.diff(padded)
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def mask_of_runs(starts: NDArray[np.intp], ends: NDArray[np.intp], length: int) -> BoolArray:
    """Inverse of runs()."""
    marks = np.zeros(length + 1, dtype=np.int32)
    np.add.at(marks, starts, 1)
    np.add.at(marks, ends, -1)
    return np.cumsum(marks[:length]) > 0


def held_mask(mask: BoolArray, hold_frames: int, gap_frames: int = 0) -> BoolArray:
    """Bridge interior false gaps shorter than gap_frames, then keep true runs ≥ hold_frames."""
    length = mask.shape[0]
    if gap_frames > 0:
        fs, fe = runs(~mask)
        # Only gaps with true on both sides: a false stretch at either end of the recording stays.
        inner = (fs > 0) & (fe < length) & (fe - fs < gap_frames)
        mask = mask | mask_of_runs(fs[inner], fe[inner], length)
    starts, ends = runs(mask)
    keep = (ends - starts) >= max(1, hold_frames)
    return mask_of_runs(starts[keep], ends[keep], length)


def centred_moving_average(x: FloatArray, width: int) -> FloatArray:
    """Centred moving average along axis 0 over `width` (odd) frames.

    Near the ends the window shrinks to the frames that exist (mean of what is
    there), unlike a zero-padded np.convolve(..., "same"), which would drag the
    first and last width//2 frames towards 0.
    """
    if width <= 1 or x.shape[0] == 0:
        return x.astype(np.float64, copy=True)
    length = x.shape[0]
    # Every window wider than 2·length − 1 covers the whole signal: same result, bounded memory.
    width = min(width, 2 * length - 1)
    half = width // 2
    kernel = np.ones(width)
    counts = np.convolve(np.pad(np.ones(length), half), kernel, mode="valid")
    out = np.empty(x.shape, dtype=np.float64)
    # One convolution per column keeps a NaN local to its window (a cumulative sum would spread it).
    for col in range(x.shape[1]):
        out[:, col] = np.convolve(np.pad(x[:, col].astype(np.float64), half), kernel, mode="valid")
    return out / counts[:, None]


# --- evaluation ---------------------------------------------------------------


def _leaf_series(leaf: Leaf, signals: Signals) -> FloatArray:
    columns = []
    for ref in leaf.series:
        array = signals.base if ref.array == "base" else getattr(signals, ref.array)
        columns.append(np.asarray(array)[:, ref.column])
    return np.stack(columns, axis=1).astype(np.float64)


def _evaluate(cond: Condition, signals: Signals, traces: list[LeafTrace]) -> BoolArray:
    if isinstance(cond, Leaf):
        values = _leaf_series(cond, signals)
        if cond.smooth_frames > 1:
            values = centred_moving_average(values, cond.smooth_frames)
        if cond.abs:
            values = np.abs(values)
        compared = _COMPARE[cond.op](values, cond.value)
        holds: BoolArray = np.asarray(compared.all(axis=1) if cond.reduce == "all" else compared.any(axis=1))
        traces.append(LeafTrace(leaf=cond, values=values, holds=holds))
        return holds
    if isinstance(cond, Not):
        return ~_evaluate(cond.item, signals, traces)
    parts = [_evaluate(item, signals, traces) for item in cond.items]
    combine = np.logical_and if isinstance(cond, AllOf) else np.logical_or
    return combine.reduce(parts)


def _pick(side: Side, held: BoolArray, start_frame: int | None) -> int | None:
    """The crossing `side.at` names in the held mask (before offset)."""
    starts, ends = runs(held)
    if starts.size == 0:
        return None
    if side.at == "first":
        return int(starts[0])
    if side.at == "last_run":
        return int(starts[-1]) if ends[-1] == held.shape[0] else None
    # first_after_start: a held run must begin at or after the threshold (one already
    # running there does not count) and strictly after t_S, so the segment has length.
    if start_frame is None:
        return None
    threshold = start_frame + max(1, side.min_duration_frames)
    idx = int(np.searchsorted(starts, threshold))
    return int(starts[idx]) if idx < starts.size else None


def _skipped(side: Side, length: int) -> SideTrace:
    empty = np.zeros(length, dtype=bool)
    return SideTrace(side, empty, empty, (), None, None, skipped=True)


def _evaluate_side(side: Side, signals: Signals, length: int, start_frame: int | None) -> SideTrace:
    traces: list[LeafTrace] = []
    condition = _evaluate(side.when, signals, traces)
    held = held_mask(condition, side.hold_frames, side.gap_frames)
    crossing = _pick(side, held, start_frame)
    frame = None
    if crossing is not None:
        frame = int(np.clip(crossing + side.offset_frames, 0, length - 1))
    return SideTrace(side, condition, held, tuple(traces), crossing, frame)


def side_frame(side: Side, signals: Signals) -> int | None:
    """The boundary one side finds in `signals` (e.g. a prefix seen so far online), or None."""
    n = signals.frame_count
    return _evaluate_side(side, signals, n, None).frame if n else None


def _check_signals(rules: Rules, signals: Signals, sides: list[Side], episode: str) -> int:
    """Frame count of the episode; RulesError when an array the rules need is absent or misshapen."""
    where = episode or rules.path
    length = int(np.asarray(signals.position).shape[0])
    if any(s.needs_base for s in sides) and signals.base is None:
        used = sorted(n for s in sides for n in s.signals_used() if n.startswith("base."))
        raise RulesError(
            where,
            f"episode has no base velocity (e.g. converted from the LeRobot copy), but rules "
            f"{rules.path} use {', '.join(used)}; convert this episode from the raw HDF5 "
            "recordings, or set its start and end in an overrides file",
        )
    needed = {ref.array for s in sides for leaf in s.leaves() for ref in leaf.series}
    for name in sorted(needed):
        array: Any = signals.base if name == "base" else getattr(signals, name)
        if array is None:
            used = sorted(n for s in sides for n in s.signals_used() if n.endswith(f".{name}"))
            raise RulesError(
                where,
                f"episode has no joint {name} (absent in its source), but rules {rules.path} use "
                f"{', '.join(used) or name}; set its start and end in an overrides file",
            )
        columns = len(BASE_FIELDS) if name == "base" else N_JOINTS
        shape = np.shape(array)
        if shape != (length, columns):
            raise RulesError(
                where,
                f"signal array '{name}' has shape {shape}, expected ({length}, {columns}) (rules {rules.path})",
            )
    return length


def detect(rules: Rules, signals: Signals, *, episode: str = "", override: Override | None = None) -> Detection:
    """Apply rules to one episode's signals.

    `episode` names the episode file in errors. Sides an `override` sets are not
    evaluated (so an episode without base velocity can be annotated when the
    base-dependent sides are overridden); a `first_after_start` end then counts
    from the override's start. Never-firing rules are a status, not an error.
    """
    skip_start = override is not None and override.start_frame is not None
    skip_end = override is not None and override.end_frame is not None
    sides = [s for s, skip in ((rules.start, skip_start), (rules.end, skip_end)) if not skip]
    length = _check_signals(rules, signals, sides, episode)

    start = _skipped(rules.start, length) if skip_start else _evaluate_side(rules.start, signals, length, None)
    t_start = override.start_frame if skip_start and override is not None else start.frame
    end = _skipped(rules.end, length) if skip_end else _evaluate_side(rules.end, signals, length, t_start)
    t_end = override.end_frame if skip_end and override is not None else end.frame

    if t_start is None:
        status = STATUS_NO_START
    elif t_end is None:
        status = STATUS_NO_END
    elif t_end <= t_start:
        status = STATUS_END_NOT_AFTER_START
    else:
        status = STATUS_OK
    return Detection(
        rules=rules,
        frame_count=length,
        start_frame=start.frame,
        end_frame=end.frame,
        status=status,
        start=start,
        end=end,
    )


def resolve(detection: Detection, override: Override | None, frame_count: int, *, episode: str = "") -> Segment:
    """Merge rule output and an override into the episode's Segment; RulesError when impossible.

    An overridden side wins; the other comes from the rule. Each side's source
    is "rule <file>#<hash> [side]" or "override: <reason>".
    """
    rules = detection.rules
    where = episode or rules.path
    frames: dict[str, tuple[int, str]] = {}
    for side in ("start", "end"):
        set_by = None if override is None else getattr(override, f"{side}_frame")
        if set_by is not None:
            frames[side] = (set_by, override.source)  # type: ignore[union-attr]
            continue
        found = getattr(detection, f"{side}_frame")
        if found is None:
            raise RulesError(
                where,
                f"rules {rules.path} found no {side} ({detection.status}); set {side}_frame or "
                f"{side}_s for this episode in {overrides_path_for(rules.path)}",
            )
        frames[side] = (found, rules.source(side))
    if override is not None:
        check_inside(override, frame_count)
    (start, start_source), (end, end_source) = frames["start"], frames["end"]
    for side, frame in (("start", start), ("end", end)):
        if not 0 <= frame < frame_count:
            raise RulesError(
                where, f"rules {rules.path}: {side} frame {frame} is outside the recording ({frame_count} frames)"
            )
    if end <= start:
        cause = f"end frame {end} ({end_source}) is not after start frame {start} ({start_source})"
        if override is not None:
            raise RulesError(override.path, f"{override.place}: {cause}" + (f" in {episode}" if episode else ""))
        raise RulesError(where, f"rules {rules.path}: {cause}")
    return Segment(start_frame=start, end_frame=end, start_source=start_source, end_source=end_source, fps=FPS)
