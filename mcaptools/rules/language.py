"""The declarative rules language: parse and validate a TOML rules file into typed dataclasses.

A rules file says, for one task, when the annotated action starts and ends, in
terms of the episode's robot signals (see docs/rules.md). Files are read with
tomllib only: there is no expression evaluation and no code in rule files.
Every validation error is a RulesError whose one-line message names the file,
the place in it (e.g. ``[end].when.all[1].signal``) and the cause.
"""

from __future__ import annotations

import difflib
import fnmatch
import hashlib
import math
import re
import tomllib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from mcaptools.contract import BASE_FIELDS, FPS, JOINT_NAMES
from mcaptools.errors import RulesError

# Per-joint arrays of contract.Signals a rule may read (action = commanded position).
SIGNAL_FIELDS: tuple[str, ...] = ("position", "velocity", "effort", "action")
BASE_SIGNALS: tuple[str, ...] = tuple(f"base.{f}" for f in BASE_FIELDS)
ALL_SIGNALS: tuple[str, ...] = BASE_SIGNALS + tuple(f"{j}.{f}" for j in JOINT_NAMES for f in SIGNAL_FIELDS)
NEEDS_FIELDS: tuple[str, ...] = ("base",) + SIGNAL_FIELDS

OPS: tuple[str, ...] = ("<", "<=", ">", ">=")
REDUCES: tuple[str, ...] = ("any", "all")
AT_MODES: tuple[str, ...] = ("first", "first_after_start", "last_run")
COMBINATORS: tuple[str, ...] = ("any", "all", "not")
SIDE_NAMES: tuple[Literal["start", "end"], ...] = ("start", "end")

TOP_KEYS: tuple[str, ...] = ("task", "description", "start", "end")
SIDE_KEYS: tuple[str, ...] = (
    "when",
    "at",
    "hold_s",
    "hold_frames",
    "gap_frames",
    "offset_s",
    "min_duration_s",
)
LEAF_KEYS: tuple[str, ...] = ("signal", "op", "value", "abs", "reduce", "smooth_frames")

IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_GLOB_CHARS = frozenset("*?[")
# Operators people type that difflib would not map to the intended one.
_OP_ALIASES: dict[str, str] = {
    "=>": ">=",
    "=<": "<=",
    "gt": ">",
    "lt": "<",
    "ge": ">=",
    "le": "<=",
    "≥": ">=",
    "≤": "<=",
}

AtMode = Literal["first", "first_after_start", "last_run"]
Reduce = Literal["any", "all"]
Op = Literal["<", "<=", ">", ">="]


# --- shared helpers (also used by overrides.py) -------------------------------


def suggest(word: str, choices: Iterable[str]) -> str:
    """' (did you mean 'x'?)' for the closest choice, or '' when nothing is close."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def type_name(value: Any) -> str:
    """The TOML name of a parsed value's type, for error messages."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "table"
    return "date/time"


def short_int(value: int) -> str:
    """An integer for a message: huge ones (which str() may refuse) by their size."""
    if value.bit_length() <= 64:
        return str(value)
    return f"{'-' if value < 0 else ''}a {value.bit_length()}-bit number"


def seconds_to_frames(seconds: float, fps: int = FPS) -> int:
    """Seconds → nearest frame count (half up, so 0.2 s at 50 fps is exactly 10)."""
    return math.floor(seconds * fps + 0.5)


# Limits on rules and overrides files, checked before tomllib sees the text (it builds a table
# per dotted-key prefix, so 50,000 nested keys take gigabytes, and nests deeper than ~1000 recurse
# past Python's stack). Real files are a few KB, nest 4–6 deep.
MAX_FILE_BYTES = 1 << 20
MAX_NESTING = 32  # tables, arrays, inline tables and dotted-key parts, together
MAX_CONDITION_DEPTH = 16  # any / all / not inside each other
MAX_SECONDS = 3600.0  # hold_s, offset_s, min_duration_s: an hour (180,000 frames)
MAX_FRAMES = 180_000  # hold_frames, gap_frames, smooth_frames
MAX_THRESHOLD = 1e9  # |value|: signals are radians, rad/s, m/s and mA
# A signal name or glob longer than this is refused before matching: fnmatch's time grows with
# the square of a pattern's length (50 000 '[' took ~65 s); the longest name is 26 characters.
MAX_SIGNAL_CHARS = 64
# Conditions (leaves and any / all / not) and glob patterns in one file, so that checking any
# admitted file stays well under a second (12 000 leaves took 1.1 s; each glob is matched
# against every signal name). The shipped files have at most 4 conditions and 2 globs.
MAX_CONDITIONS = 1024
MAX_GLOBS = 256


def check_nesting(text: str, path: Path) -> None:
    """RulesError when brackets, braces and dotted keys nest deeper than MAX_NESTING at any
    point (a linear scan that skips strings and comments; nothing is parsed)."""
    depth = 0  # open [ and {
    dots = 0  # dots in the current key or value token
    line = 1
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":
            quote = c * 3 if text.startswith(c * 3, i) else c
            j = i + len(quote)
            while j < n:
                if text[j] == "\\" and c == '"':
                    j += 2
                    continue
                if text.startswith(quote, j):
                    break
                if text[j] == "\n" and len(quote) == 1:
                    break  # a broken string: tomllib reports it
                j += 1
            line += text.count("\n", i, j)
            i = j if j < n and text[j] == "\n" else j + len(quote)
            continue
        if c == "#":
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        if c in "[{":
            depth += 1
            dots = 0
        elif c in "]}":
            depth -= 1
            dots = 0
        elif c == ".":
            dots += 1
        elif c in "=,\n":
            dots = 0
            line += c == "\n"
        if depth + dots > MAX_NESTING:
            raise RulesError(
                path, f"line {line}: nested deeper than {MAX_NESTING} levels (tables, arrays and dotted keys)"
            )
        i += 1


def read_toml(path: Path, what: str) -> tuple[dict[str, Any], bytes]:
    """Read and parse a TOML file; any failure is a one-line RulesError naming the line."""
    try:
        size = path.stat().st_size
        if path.is_file() and size > MAX_FILE_BYTES:
            raise RulesError(path, f"{what} file is {size} bytes; the limit is {MAX_FILE_BYTES} (1 MiB)")
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise RulesError(path, f"{what} file is over the {MAX_FILE_BYTES}-byte limit (1 MiB)")
    except FileNotFoundError:
        raise RulesError(path, f"{what} file not found") from None
    except IsADirectoryError:
        raise RulesError(path, f"{what} path is a folder, not a file") from None
    except OSError as err:
        raise RulesError(path, f"cannot read {what} file: {err.strerror or err}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise RulesError(path, f"not UTF-8 text (bad byte at offset {err.start})") from None
    check_nesting(text, path)
    try:
        doc = tomllib.loads(text)
    except RecursionError:  # not reached within MAX_NESTING; kept as a last line of defence
        raise RulesError(path, f"nested too deeply (limit {MAX_NESTING} levels)") from None
    except tomllib.TOMLDecodeError as err:
        msg = " ".join(str(err).split())
        at = re.search(r"\s*\(at line (\d+), column (\d+)\)$", msg)
        if at:
            cause = f"line {at[1]}: TOML syntax error: {msg[: at.start()]} (column {at[2]})"
        else:
            last = max(1, len(text.splitlines()))
            msg = re.sub(r"\s*\(at end of document\)$", "", msg)
            cause = f"line {last}: TOML syntax error: {msg} (at end of file)"
        raise RulesError(path, cause) from None
    except ValueError as err:  # tomllib's int() of a number over Python's 4300-digit limit
        raise RulesError(path, f"TOML value out of range ({str(err).split(';')[0][:100]})") from None
    return doc, data


def content_hash(data: bytes) -> str:
    """sha256 of a file's bytes, first 12 hex digits (names the exact rules version used)."""
    return hashlib.sha256(data).hexdigest()[:12]


def is_glob(pattern: str) -> bool:
    """Whether a signal name uses fnmatch wildcards."""
    return any(c in _GLOB_CHARS for c in pattern)


# --- the typed rules ----------------------------------------------------------


@dataclass(frozen=True)
class SignalRef:
    """One raw series: `name` read from column `column` of Signals.<array>."""

    name: str  # "base.linear" or "left_gripper.effort"
    array: str  # "base" or one of SIGNAL_FIELDS
    column: int

    @property
    def kind(self) -> str:
        """What is measured (and so its unit): 'base.linear', 'base.angular' or a joint field."""
        return self.name if self.array == "base" else self.array


@dataclass(frozen=True)
class Leaf:
    """A comparison of one or more series against a threshold."""

    place: str  # e.g. "[end].when.all[1]"
    selection: tuple[str, ...]  # names / glob patterns as written
    series: tuple[SignalRef, ...]  # what the selection resolved to, in contract order
    op: Op
    value: float
    abs: bool = False
    reduce: Reduce | None = None  # required when len(series) > 1
    smooth_frames: int = 1  # centred moving average width; 1 = no smoothing

    def describe(self) -> str:
        """Readable form, e.g. 'all |*_shoulder.velocity| < 0.4 (2 series)'."""
        names = ", ".join(self.selection)
        body = f"|{names}|" if self.abs else names
        if self.smooth_frames > 1:
            body = f"MA{self.smooth_frames}({body})"
        text = f"{body} {self.op} {self.value:g}"
        if len(self.series) > 1:
            text = f"{self.reduce} {text} ({len(self.series)} series)"
        return text


@dataclass(frozen=True)
class AnyOf:
    """True where any sub-condition is true."""

    place: str
    items: tuple[Condition, ...]

    def describe(self) -> str:
        return "any(" + "; ".join(c.describe() for c in self.items) + ")"


@dataclass(frozen=True)
class AllOf:
    """True where every sub-condition is true."""

    place: str
    items: tuple[Condition, ...]

    def describe(self) -> str:
        return "all(" + "; ".join(c.describe() for c in self.items) + ")"


@dataclass(frozen=True)
class Not:
    """True where the sub-condition is false."""

    place: str
    item: Condition

    def describe(self) -> str:
        return f"not({self.item.describe()})"


Condition = Leaf | AnyOf | AllOf | Not


def iter_leaves(cond: Condition) -> Iterator[Leaf]:
    """The leaves of a condition tree, depth first in file order."""
    if isinstance(cond, Leaf):
        yield cond
    elif isinstance(cond, Not):
        yield from iter_leaves(cond.item)
    else:
        for item in cond.items:
            yield from iter_leaves(item)


@dataclass(frozen=True)
class Side:
    """One boundary rule: the [start] or [end] section, all durations in frames."""

    name: Literal["start", "end"]
    when: Condition
    at: AtMode
    hold_frames: int = 1  # a true run shorter than this does not count (≥ 1)
    gap_frames: int = 0  # false gaps shorter than this inside a true run are bridged
    offset_frames: int = 0  # added to the chosen crossing, then clamped into the recording
    min_duration_frames: int = 0  # first_after_start only: earliest end is t_S + this

    def leaves(self) -> tuple[Leaf, ...]:
        return tuple(iter_leaves(self.when))

    def signals_used(self) -> set[str]:
        return {ref.name for leaf in self.leaves() for ref in leaf.series}

    @property
    def needs_base(self) -> bool:
        return any(name.startswith("base.") for name in self.signals_used())


@dataclass(frozen=True)
class Rules:
    """A validated rules file."""

    task: str
    path: Path
    content_hash: str  # sha256 of the file bytes, first 12 hex digits
    start: Side
    end: Side
    description: str = ""

    @property
    def name(self) -> str:
        return self.path.name

    def side(self, name: str) -> Side:
        if name not in SIDE_NAMES:
            raise ValueError(f"side must be 'start' or 'end', not {name!r}")
        return self.start if name == "start" else self.end

    def source(self, side: str) -> str:
        """Provenance string for a Segment side, e.g. 'rule cabinet.toml#3f2a9c01ab12 [start]'."""
        return f"rule {self.name}#{self.content_hash} [{side}]"

    def signals_used(self) -> set[str]:
        """Raw signals the rules read, e.g. {'base.linear', 'left_shoulder.velocity'}."""
        return self.start.signals_used() | self.end.signals_used()

    def needs(self, field_name: str) -> bool:
        """Whether any rule reads Signals.<field_name> ('base', 'position', 'velocity', …)."""
        if field_name not in NEEDS_FIELDS:
            raise ValueError(f"field must be one of {', '.join(NEEDS_FIELDS)}, not {field_name!r}")
        if field_name == "base":
            return self.needs_base
        return any(n.endswith(f".{field_name}") and not n.startswith("base.") for n in self.signals_used())

    @property
    def needs_base(self) -> bool:
        return self.start.needs_base or self.end.needs_base

    def describe(self) -> str:
        """A few lines summarising the rules, for `mcapprog rules check`."""
        lines = [f"task {self.task}: {self.name}#{self.content_hash}"]
        if self.description:
            lines.append(f"  {self.description}")
        for side in (self.start, self.end):
            extra = [f"hold {side.hold_frames} frames"] if side.hold_frames > 1 else []
            if side.gap_frames:
                extra.append(f"gaps < {side.gap_frames} frames bridged")
            if side.min_duration_frames:
                extra.append(f"≥ {side.min_duration_frames} frames after start")
            if side.offset_frames:
                extra.append(f"offset {side.offset_frames:+d} frames")
            tail = f" [{', '.join(extra)}]" if extra else ""
            lines.append(f"  {side.name}: {side.at} of {side.when.describe()}{tail}")
        lines.append(f"  signals: {', '.join(sorted(self.signals_used()))}")
        return "\n".join(lines)


# --- parsing ------------------------------------------------------------------


class _Parser:
    """Validates one parsed TOML document; every error carries the file and the place."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.conditions = 0
        self.globs = 0

    def err(self, place: str, cause: str) -> RulesError:
        return RulesError(self.path, f"{place}: {cause}")

    def check_keys(self, table: dict[str, Any], allowed: Sequence[str], place: str, hints: Sequence[str] = ()) -> None:
        for key in table:
            if key not in allowed:
                raise self.err(place, f"unknown key '{key}'{suggest(key, (*allowed, *hints))}")

    def number(self, value: Any, place: str, what: str, limit: float = MAX_THRESHOLD) -> float:
        """A finite number with |value| ≤ limit."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            shown = f" {value!r:.40}" if isinstance(value, str) else ""
            raise self.err(place, f"{what} must be a number, got {type_name(value)}{shown}")
        if isinstance(value, int) and abs(value) > limit:
            raise self.err(place, f"{what} = {short_int(value)} is out of range (|{what}| ≤ {limit:g})")
        if not math.isfinite(value):
            raise self.err(place, f"{what} must be finite, got {value}")
        if abs(value) > limit:
            shown = short_int(value) if isinstance(value, int) else f"{value:.6g}"
            raise self.err(place, f"{what} = {shown} is out of range (|{what}| ≤ {limit:g})")
        return float(value)

    def integer(self, value: Any, place: str, what: str, limit: int = MAX_FRAMES) -> int:
        """An integer with |value| ≤ limit."""
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.err(place, f"{what} must be an integer, got {type_name(value)}")
        if abs(value) > limit:
            shown = short_int(value)
            raise self.err(place, f"{what} = {shown} is out of range (|{what}| ≤ {limit})")
        return value

    # --- top level ---

    def rules(self, doc: dict[str, Any], data: bytes) -> Rules:
        self.check_keys(doc, TOP_KEYS, "top level")
        if "task" not in doc:
            raise self.err("top level", "missing 'task' (the task name, e.g. task = \"cabinet\")")
        task = doc["task"]
        if not isinstance(task, str):
            raise self.err("task", f"must be a string, got {type_name(task)}")
        if not IDENTIFIER.match(task):
            raise self.err("task", f"{task!r} is not an identifier (letters, digits, _)")
        description = doc.get("description", "")
        if not isinstance(description, str):
            raise self.err("description", f"must be a string, got {type_name(description)}")
        sides: dict[str, Side] = {}
        for name in SIDE_NAMES:
            if name not in doc:
                raise self.err("top level", f"missing [{name}] section")
            sides[name] = self.side(name, doc[name])
        return Rules(
            task=task,
            path=self.path,
            content_hash=content_hash(data),
            start=sides["start"],
            end=sides["end"],
            description=description.strip(),
        )

    def side(self, name: Literal["start", "end"], table: Any) -> Side:
        place = f"[{name}]"
        if not isinstance(table, dict):
            raise self.err(place, f"must be a table (a [{name}] section), got {type_name(table)}")
        self.check_keys(table, SIDE_KEYS, place)
        if "when" not in table:
            raise self.err(place, "missing 'when' (the condition)")
        when = self.condition(table["when"], f"{place}.when")

        if "at" not in table:
            raise self.err(place, f"missing 'at' (one of {', '.join(repr(a) for a in AT_MODES)})")
        at = table["at"]
        if not isinstance(at, str):
            raise self.err(f"{place}.at", f"must be a string, got {type_name(at)}")
        if at not in AT_MODES:
            raise self.err(
                f"{place}.at",
                f"unknown at '{at}'{suggest(at, AT_MODES)}; use one of {', '.join(AT_MODES)}",
            )
        if at == "first_after_start" and name == "start":
            raise self.err(f"{place}.at", "'first_after_start' only applies to [end]")

        if "hold_s" in table and "hold_frames" in table:
            raise self.err(place, "give hold_s or hold_frames, not both")
        hold = 0
        if "hold_s" in table:
            hold_s = self.number(table["hold_s"], f"{place}.hold_s", "hold_s", MAX_SECONDS)
            if hold_s < 0:
                raise self.err(f"{place}.hold_s", f"hold must be ≥ 0, got {hold_s:g}")
            hold = seconds_to_frames(hold_s)
        if "hold_frames" in table:
            hold = self.integer(table["hold_frames"], f"{place}.hold_frames", "hold_frames")
            if hold < 0:
                raise self.err(f"{place}.hold_frames", f"hold must be ≥ 0, got {hold}")

        gap = 0
        if "gap_frames" in table:
            gap = self.integer(table["gap_frames"], f"{place}.gap_frames", "gap_frames")
            if gap < 0:
                raise self.err(f"{place}.gap_frames", f"gap_frames must be ≥ 0, got {gap}")

        offset = 0
        if "offset_s" in table:
            offset = seconds_to_frames(self.number(table["offset_s"], f"{place}.offset_s", "offset_s", MAX_SECONDS))

        min_duration = 0
        if "min_duration_s" in table:
            if at != "first_after_start":
                raise self.err(f"{place}.min_duration_s", 'only applies with at = "first_after_start"')
            value = self.number(table["min_duration_s"], f"{place}.min_duration_s", "min_duration_s", MAX_SECONDS)
            if value < 0:
                raise self.err(f"{place}.min_duration_s", f"must be ≥ 0, got {value:g}")
            min_duration = seconds_to_frames(value)

        return Side(
            name=name,
            when=when,
            at=at,  # type: ignore[arg-type]  # checked against AT_MODES above
            hold_frames=max(1, hold),
            gap_frames=gap,
            offset_frames=offset,
            min_duration_frames=min_duration,
        )

    # --- conditions ---

    def condition(self, value: Any, place: str, depth: int = 0) -> Condition:
        if depth > MAX_CONDITION_DEPTH:
            raise self.err(place, f"conditions nested deeper than {MAX_CONDITION_DEPTH} levels (any / all / not)")
        self.conditions += 1
        if self.conditions > MAX_CONDITIONS:
            raise self.err(place, f"more than {MAX_CONDITIONS} conditions in one file")
        if not isinstance(value, dict):
            raise self.err(
                place,
                "a condition must be a table: { signal = …, op = …, value = … }, "
                f"{{ any = [...] }}, {{ all = [...] }} or {{ not = {{...}} }}, got {type_name(value)}",
            )
        combinators = [k for k in COMBINATORS if k in value]
        if not combinators:
            return self.leaf(value, place)
        if len(value) != 1:
            other = next(k for k in value if k != combinators[0])
            raise self.err(
                place,
                f"'{combinators[0]}' must be alone in its table (found '{other}' beside it); nest conditions instead",
            )
        kind = combinators[0]
        inner = value[kind]
        here = f"{place}.{kind}"
        if kind == "not":
            return Not(place=place, item=self.condition(inner, here, depth + 1))
        if not isinstance(inner, list) or not inner:
            got = "an empty array" if isinstance(inner, list) else type_name(inner)
            raise self.err(here, f"must be a non-empty array of conditions, got {got}")
        items = tuple(self.condition(c, f"{here}[{i}]", depth + 1) for i, c in enumerate(inner))
        return AnyOf(place, items) if kind == "any" else AllOf(place, items)

    def leaf(self, table: dict[str, Any], place: str) -> Leaf:
        self.check_keys(table, LEAF_KEYS, place, hints=COMBINATORS)
        for key in ("signal", "op", "value"):
            if key not in table:
                raise self.err(place, f"missing '{key}'")

        raw = table["signal"]
        if isinstance(raw, str):
            selection: tuple[str, ...] = (raw,)
            places = [f"{place}.signal"]
        elif isinstance(raw, list) and raw:
            for i, item in enumerate(raw):
                if not isinstance(item, str):
                    raise self.err(f"{place}.signal[{i}]", f"must be a string, got {type_name(item)}")
            selection = tuple(raw)
            places = [f"{place}.signal[{i}]" for i in range(len(raw))]
        else:
            got = "an empty array" if isinstance(raw, list) else type_name(raw)
            raise self.err(f"{place}.signal", f"must be a signal name or a non-empty array of them, got {got}")
        names: list[str] = []
        for pattern, where in zip(selection, places, strict=True):
            for name in self.resolve_signal(pattern, where):
                if name not in names:
                    names.append(name)
        names.sort(key=ALL_SIGNALS.index)
        series = tuple(_signal_ref(n) for n in names)
        kinds = list(dict.fromkeys(ref.kind for ref in series))
        if len(kinds) > 1:
            raise self.err(
                f"{place}.signal",
                f"selection mixes {', '.join(kinds)}; one threshold compares one kind of signal",
            )

        op = table["op"]
        if not isinstance(op, str):
            raise self.err(f"{place}.op", f"must be a string, got {type_name(op)}")
        if op not in OPS:
            if op in _OP_ALIASES:
                hint = f" (did you mean '{_OP_ALIASES[op]}'?)"
            elif op in ("=", "==", "!="):
                hint = " (equality is not supported on measured signals)"
            else:
                hint = suggest(op, OPS)
            raise self.err(f"{place}.op", f"unknown operator '{op}'{hint}; use one of {', '.join(OPS)}")

        value = self.number(table["value"], f"{place}.value", "threshold")

        use_abs = table.get("abs", False)
        if not isinstance(use_abs, bool):
            raise self.err(f"{place}.abs", f"must be true or false, got {type_name(use_abs)}")

        reduce = table.get("reduce")
        if reduce is not None:
            if not isinstance(reduce, str):
                raise self.err(f"{place}.reduce", f"must be a string, got {type_name(reduce)}")
            if reduce not in REDUCES:
                raise self.err(
                    f"{place}.reduce", f"unknown reduce '{reduce}'{suggest(reduce, REDUCES)}; use 'any' or 'all'"
                )
        elif len(series) > 1:
            raise self.err(
                place,
                f'selection has {len(series)} series ({", ".join(names)}); say reduce = "any" or reduce = "all"',
            )

        smooth = 1
        if "smooth_frames" in table:
            smooth = self.integer(table["smooth_frames"], f"{place}.smooth_frames", "smooth_frames")
            if smooth < 1 or smooth % 2 == 0:
                raise self.err(
                    f"{place}.smooth_frames",
                    f"must be an odd number of frames ≥ 1 (a centred window), got {smooth}",
                )

        return Leaf(
            place=place,
            selection=selection,
            series=series,
            op=op,  # type: ignore[arg-type]  # checked against OPS above
            value=value,
            abs=use_abs,
            reduce=reduce,  # type: ignore[arg-type]  # checked against REDUCES above
            smooth_frames=smooth,
        )

    def resolve_signal(self, pattern: str, place: str) -> list[str]:
        """Names a signal name or glob selects; a clear error when it selects nothing."""
        if len(pattern) > MAX_SIGNAL_CHARS:
            raise self.err(
                place, f"signal name or pattern is {len(pattern)} characters; the limit is {MAX_SIGNAL_CHARS}"
            )
        if is_glob(pattern):
            self.globs += 1
            if self.globs > MAX_GLOBS:
                raise self.err(place, f"more than {MAX_GLOBS} signal patterns in one file")
            matches = [n for n in ALL_SIGNALS if fnmatch.fnmatchcase(n, pattern)]
        else:
            matches = [pattern] if pattern in ALL_SIGNALS else []
        if matches:
            return matches
        raise self.err(place, self.why_no_signal(pattern))

    @staticmethod
    def why_no_signal(pattern: str) -> str:
        shape = "signals are 'base.linear', 'base.angular' or '<joint>.<position|velocity|effort|action>'"
        if "." not in pattern:
            hint = suggest(pattern, ALL_SIGNALS)
            if pattern in JOINT_NAMES:
                hint = f" (did you mean '{pattern}.velocity'?)"
            return f"unknown signal '{pattern}'{hint}; {shape}"
        head, tail = pattern.rsplit(".", 1)
        if head == "base":
            if is_glob(tail):
                return f"pattern '{tail}' matches no base signal (linear, angular)"
            return f"unknown base signal '{tail}'{suggest(tail, BASE_FIELDS)}; base signals are linear, angular"
        if is_glob(head):
            if not any(fnmatch.fnmatchcase(j, head) for j in JOINT_NAMES):
                return f"pattern '{head}' matches no joint"
        elif head not in JOINT_NAMES:
            return f"unknown joint '{head}'{suggest(head, JOINT_NAMES)}"
        if is_glob(tail):
            if not any(fnmatch.fnmatchcase(f, tail) for f in SIGNAL_FIELDS):
                return f"pattern '{tail}' matches no joint field (position, velocity, effort, action)"
        elif tail not in SIGNAL_FIELDS:
            return (
                f"unknown joint field '{tail}'{suggest(tail, SIGNAL_FIELDS)}; "
                "joint fields are position, velocity, effort, action"
            )
        return f"pattern '{pattern}' matches no signal; {shape}"


def _signal_ref(name: str) -> SignalRef:
    head, tail = name.rsplit(".", 1)
    if head == "base":
        return SignalRef(name=name, array="base", column=BASE_FIELDS.index(tail))
    return SignalRef(name=name, array=tail, column=JOINT_NAMES.index(head))


def parse_rules(doc: dict[str, Any], data: bytes, path: Path) -> Rules:
    """Validate an already-parsed TOML document (data = the raw bytes, for the hash)."""
    return _Parser(path).rules(doc, data)


def load_rules(path: str | Path) -> Rules:
    """Read, parse and validate a rules file; RulesError on any problem."""
    path = Path(path)
    doc, data = read_toml(path, "rules")
    return parse_rules(doc, data, path)
