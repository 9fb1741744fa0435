"""Every rules-file validation error: one line, naming the file, the place and the cause."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import run_app

from mcaptools.errors import RulesError
from mcaptools.rules import load_rules

START = 'when = { signal = "base.linear", op = ">", value = 0.2 }\nat = "first"\n'
END = 'when = { signal = "left_gripper.effort", op = "<", value = 100 }\nat = "last_run"\n'


def doc(start: str = START, end: str = END, top: str = 'task = "t"\n') -> str:
    return f"{top}[start]\n{start}[end]\n{end}"


def start_when(when: str, extra: str = 'at = "first"\n') -> str:
    return doc(start=f"when = {when}\n{extra}")


def end_when(when: str, extra: str = 'at = "last_run"\n') -> str:
    return doc(end=f"when = {when}\n{extra}")


SIGNALS_SHAPE = "signals are 'base.linear', 'base.angular' or '<joint>.<position|velocity|effort|action>'"

CASES: list[tuple[str, str, str]] = [
    # (id, file text, "place: cause")
    (
        "toml-syntax",
        'task = "t"\n[start\n',
        "line 2: TOML syntax error: Expected ']' at the end of a table declaration (column 7)",
    ),
    (
        "toml-duplicate-key",
        'task = "t"\ntask = "u"\n',
        "line 2: TOML syntax error: Cannot overwrite a value (column 11)",
    ),
    ("toml-eof", 'task = "t"\ndescription = "abc', "line 2: TOML syntax error: Unterminated string (at end of file)"),
    ("missing-task", doc(top=""), "top level: missing 'task' (the task name, e.g. task = \"cabinet\")"),
    ("task-type", doc(top="task = 3\n"), "task: must be a string, got integer"),
    ("task-identifier", doc(top='task = "pour tea"\n'), "task: 'pour tea' is not an identifier (letters, digits, _)"),
    ("description-type", doc(top='task = "t"\ndescription = 1\n'), "description: must be a string, got integer"),
    ("unknown-top-key", doc(top='task = "t"\nstrat = 1\n'), "top level: unknown key 'strat' (did you mean 'start'?)"),
    ("missing-start", f'task = "t"\n[end]\n{END}', "top level: missing [start] section"),
    ("missing-end", f'task = "t"\n[start]\n{START}', "top level: missing [end] section"),
    (
        "side-not-table",
        f'task = "t"\nstart = 3\n[end]\n{END}',
        "[start]: must be a table (a [start] section), got integer",
    ),
    ("unknown-side-key", doc(start=START + "hold = 3\n"), "[start]: unknown key 'hold' (did you mean 'hold_s'?)"),
    ("missing-when", doc(start='at = "first"\n'), "[start]: missing 'when' (the condition)"),
    (
        "missing-at",
        doc(end='when = { signal = "left_gripper.effort", op = "<", value = 100 }\n'),
        "[end]: missing 'at' (one of 'first', 'first_after_start', 'last_run')",
    ),
    (
        "bad-at",
        end_when('{ signal = "left_gripper.effort", op = "<", value = 1 }', 'at = "last"\n'),
        "[end].at: unknown at 'last' (did you mean 'last_run'?); use one of first, first_after_start, last_run",
    ),
    (
        "at-type",
        end_when('{ signal = "left_gripper.effort", op = "<", value = 1 }', "at = 1\n"),
        "[end].at: must be a string, got integer",
    ),
    (
        "first-after-start-in-start",
        start_when('{ signal = "base.linear", op = ">", value = 0.2 }', 'at = "first_after_start"\n'),
        "[start].at: 'first_after_start' only applies to [end]",
    ),
    ("negative-hold-s", doc(start=START + "hold_s = -0.1\n"), "[start].hold_s: hold must be ≥ 0, got -0.1"),
    ("negative-hold-frames", doc(start=START + "hold_frames = -3\n"), "[start].hold_frames: hold must be ≥ 0, got -3"),
    (
        "hold-frames-float",
        doc(start=START + "hold_frames = 2.5\n"),
        "[start].hold_frames: hold_frames must be an integer, got float",
    ),
    (
        "hold-s-string",
        doc(start=START + 'hold_s = "0.2"\n'),
        "[start].hold_s: hold_s must be a number, got string '0.2'",
    ),
    (
        "both-holds",
        doc(start=START + "hold_s = 0.2\nhold_frames = 10\n"),
        "[start]: give hold_s or hold_frames, not both",
    ),
    ("negative-gap", doc(end=END + "gap_frames = -1\n"), "[end].gap_frames: gap_frames must be ≥ 0, got -1"),
    ("offset-bool", doc(end=END + "offset_s = true\n"), "[end].offset_s: offset_s must be a number, got boolean"),
    ("offset-inf", doc(end=END + "offset_s = inf\n"), "[end].offset_s: offset_s must be finite, got inf"),
    (
        "min-duration-without-first-after-start",
        doc(end=END + "min_duration_s = 1.0\n"),
        '[end].min_duration_s: only applies with at = "first_after_start"',
    ),
    (
        "negative-min-duration",
        end_when(
            '{ signal = "left_gripper.effort", op = "<", value = 1 }', 'at = "first_after_start"\nmin_duration_s = -1\n'
        ),
        "[end].min_duration_s: must be ≥ 0, got -1",
    ),
    (
        "condition-not-table",
        start_when('"base.linear > 0.2"'),
        "[start].when: a condition must be a table: { signal = …, op = …, value = … }, "
        "{ any = [...] }, { all = [...] } or { not = {...} }, got string",
    ),
    ("missing-signal", start_when('{ op = ">", value = 1 }'), "[start].when: missing 'signal'"),
    ("missing-op", start_when('{ signal = "base.linear", value = 1 }'), "[start].when: missing 'op'"),
    ("missing-value", start_when('{ signal = "base.linear", op = ">" }'), "[start].when: missing 'value'"),
    (
        "unknown-leaf-key",
        start_when('{ signal = "base.linear", op = ">", valu = 1 }'),
        "[start].when: unknown key 'valu' (did you mean 'value'?)",
    ),
    (
        "unknown-joint",
        start_when('{ signal = "left_elbw.velocity", op = ">", value = 1 }'),
        "[start].when.signal: unknown joint 'left_elbw' (did you mean 'left_elbow'?)",
    ),
    (
        "unknown-joint-field",
        start_when('{ signal = "left_elbow.velocty", op = ">", value = 1 }'),
        "[start].when.signal: unknown joint field 'velocty' (did you mean 'velocity'?); "
        "joint fields are position, velocity, effort, action",
    ),
    (
        "unknown-base-signal",
        start_when('{ signal = "base.lineer", op = ">", value = 1 }'),
        "[start].when.signal: unknown base signal 'lineer' (did you mean 'linear'?); base signals are linear, angular",
    ),
    (
        "joint-without-field",
        start_when('{ signal = "left_elbow", op = ">", value = 1 }'),
        f"[start].when.signal: unknown signal 'left_elbow' (did you mean 'left_elbow.velocity'?); {SIGNALS_SHAPE}",
    ),
    (
        "glob-matches-no-joint",
        start_when('{ signal = "*_shouldr.velocity", op = ">", value = 1, reduce = "all" }'),
        "[start].when.signal: pattern '*_shouldr' matches no joint",
    ),
    (
        "glob-matches-no-field",
        start_when('{ signal = "left_elbow.vel*x", op = ">", value = 1 }'),
        "[start].when.signal: pattern 'vel*x' matches no joint field (position, velocity, effort, action)",
    ),
    (
        "nested-place",
        end_when(
            '{ all = [{ signal = "left_gripper.effort", op = "<", value = 1 }, '
            '{ signal = "rigth_gripper.effort", op = "<", value = 1 }] }'
        ),
        "[end].when.all[1].signal: unknown joint 'rigth_gripper' (did you mean 'right_gripper'?)",
    ),
    (
        "deeply-nested-place",
        end_when('{ any = [{ not = { signal = "left_gripper.effrt", op = "<", value = 1 } }] }'),
        "[end].when.any[0].not.signal: unknown joint field 'effrt' (did you mean 'effort'?); "
        "joint fields are position, velocity, effort, action",
    ),
    (
        "list-element",
        end_when('{ signal = ["left_elbow.velocity", "right_elbw.velocity"], op = "<", value = 1, reduce = "all" }'),
        "[end].when.signal[1]: unknown joint 'right_elbw' (did you mean 'right_elbow'?)",
    ),
    (
        "list-element-type",
        end_when('{ signal = [3], op = "<", value = 1 }'),
        "[end].when.signal[0]: must be a string, got integer",
    ),
    (
        "empty-signal-list",
        end_when('{ signal = [], op = "<", value = 1 }'),
        "[end].when.signal: must be a signal name or a non-empty array of them, got an empty array",
    ),
    (
        "mixed-kinds",
        end_when('{ signal = "left_gripper.*", op = "<", value = 1, reduce = "all" }'),
        "[end].when.signal: selection mixes position, velocity, effort, action; one threshold compares one kind of signal",
    ),
    (
        "op-alias",
        start_when('{ signal = "base.linear", op = "=>", value = 1 }'),
        "[start].when.op: unknown operator '=>' (did you mean '>='?); use one of <, <=, >, >=",
    ),
    (
        "op-equality",
        start_when('{ signal = "base.linear", op = "==", value = 1 }'),
        "[start].when.op: unknown operator '==' (equality is not supported on measured signals); use one of <, <=, >, >=",
    ),
    (
        "op-typo",
        start_when('{ signal = "base.linear", op = "<<", value = 1 }'),
        "[start].when.op: unknown operator '<<' (did you mean '<'?); use one of <, <=, >, >=",
    ),
    (
        "op-type",
        start_when('{ signal = "base.linear", op = 1, value = 1 }'),
        "[start].when.op: must be a string, got integer",
    ),
    (
        "threshold-string",
        start_when('{ signal = "base.linear", op = ">", value = "0.2" }'),
        "[start].when.value: threshold must be a number, got string '0.2'",
    ),
    (
        "threshold-bool",
        start_when('{ signal = "base.linear", op = ">", value = true }'),
        "[start].when.value: threshold must be a number, got boolean",
    ),
    (
        "threshold-nan",
        start_when('{ signal = "base.linear", op = ">", value = nan }'),
        "[start].when.value: threshold must be finite, got nan",
    ),
    (
        "abs-type",
        start_when('{ signal = "base.linear", op = ">", value = 1, abs = "yes" }'),
        "[start].when.abs: must be true or false, got string",
    ),
    (
        "reduce-missing",
        end_when('{ signal = "*_gripper.effort", op = "<", value = -500 }'),
        "[end].when: selection has 2 series (left_gripper.effort, right_gripper.effort); "
        'say reduce = "any" or reduce = "all"',
    ),
    (
        "reduce-unknown",
        end_when('{ signal = "*_gripper.effort", op = "<", value = -500, reduce = "alll" }'),
        "[end].when.reduce: unknown reduce 'alll' (did you mean 'all'?); use 'any' or 'all'",
    ),
    (
        "reduce-type",
        end_when('{ signal = "*_gripper.effort", op = "<", value = -500, reduce = 1 }'),
        "[end].when.reduce: must be a string, got integer",
    ),
    (
        "smooth-even",
        start_when('{ signal = "base.linear", op = ">", value = 1, smooth_frames = 4 }'),
        "[start].when.smooth_frames: must be an odd number of frames ≥ 1 (a centred window), got 4",
    ),
    (
        "smooth-zero",
        start_when('{ signal = "base.linear", op = ">", value = 1, smooth_frames = 0 }'),
        "[start].when.smooth_frames: must be an odd number of frames ≥ 1 (a centred window), got 0",
    ),
    (
        "smooth-float",
        start_when('{ signal = "base.linear", op = ">", value = 1, smooth_frames = 5.0 }'),
        "[start].when.smooth_frames: smooth_frames must be an integer, got float",
    ),
    (
        "combinator-with-leaf-keys",
        end_when('{ any = [{ signal = "left_gripper.effort", op = "<", value = 1 }], op = "<" }'),
        "[end].when: 'any' must be alone in its table (found 'op' beside it); nest conditions instead",
    ),
    (
        "empty-all",
        end_when("{ all = [] }"),
        "[end].when.all: must be a non-empty array of conditions, got an empty array",
    ),
    ("any-not-array", end_when("{ any = 3 }"), "[end].when.any: must be a non-empty array of conditions, got integer"),
    (
        "not-not-table",
        end_when("{ not = 3 }"),
        "[end].when.not: a condition must be a table: { signal = …, op = …, value = … }, "
        "{ any = [...] }, { all = [...] } or { not = {...} }, got integer",
    ),
    (
        "combinator-typo",
        end_when('{ anny = [{ signal = "left_gripper.effort", op = "<", value = 1 }] }'),
        "[end].when: unknown key 'anny' (did you mean 'any'?)",
    ),
]


@pytest.mark.parametrize(("text", "expected"), [(t, e) for _, t, e in CASES], ids=[c[0] for c in CASES])
def test_validation_error(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(RulesError) as info:
        load_rules(path)
    message = str(info.value)
    assert message == f"{path}: {expected}"
    assert "\n" not in message
    assert info.value.path == str(path)
    # The `rules check` verb reports the same, one line.
    r = run_app("rules", "check", path)
    assert (r.returncode, r.stderr.strip()) == (1, f"error: {message}")


def test_case_ids_are_unique() -> None:
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids))


def test_file_not_found(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(RulesError) as info:
        load_rules(path)
    assert str(info.value) == f"{path}: rules file not found"


def test_folder_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(RulesError) as info:
        load_rules(tmp_path)
    assert str(info.value) == f"{tmp_path}: rules path is a folder, not a file"


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'task = "t"\ndescription = "caf\xe9"\n')
    with pytest.raises(RulesError) as info:
        load_rules(path)
    assert str(info.value) == f"{path}: not UTF-8 text (bad byte at offset 29)"


def test_valid_baseline_parses(tmp_path: Path) -> None:
    """The templates the cases mutate are themselves valid, so each case tests one fault."""
    path = tmp_path / "ok.toml"
    path.write_text(doc())
    assert load_rules(path).task == "t"
    path.write_text(
        end_when(
            '{ signal = "left_gripper.effort", op = "<", value = 1 }', 'at = "first_after_start"\nmin_duration_s = 1\n'
        )
    )
    assert load_rules(path).end.min_duration_frames == 50
