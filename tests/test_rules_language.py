"""The rules language: what valid files parse into (errors are in test_rules_errors.py)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from mcaptools.contract import JOINT_NAMES, TASKS
from mcaptools.errors import RulesError
from mcaptools.rules import ALL_SIGNALS, AllOf, AnyOf, Leaf, Not, load_rules

RULES_DIR = Path(__file__).resolve().parents[1] / "rules"

# What each shipped file reads, per Table 1 and the readings in docs/rules.md.
EXPECTED = {
    "cabinet": (
        ("base.linear", True, ">", 0.2, None),
        (("left_shoulder", "left_elbow", "right_shoulder", "right_elbow"), True, "<", 0.4, "all"),
    ),
    "chair": (
        ("base.angular", True, ">", 0.3, None),
        (("left_gripper", "right_gripper"), False, "<", -500.0, "any"),
    ),
    "elevator": (("base.linear", True, ">", 0.3, None), ("base.angular", True, "<", 0.3, None)),
    "shrimp": (
        ("right_gripper.effort", False, ">", 200.0, None),
        ("left_gripper.effort", False, "<", 600.0, None),
    ),
    "wash_pan": (
        ("left_gripper.effort", False, ">", 150.0, None),
        ("left_gripper.effort", False, "<", 100.0, None),
    ),
    "wipe_wine": (
        ("base.linear", True, ">", 0.25, None),
        (
            (
                "left_shoulder",
                "left_elbow",
                "left_wrist_angle",
                "right_shoulder",
                "right_elbow",
                "right_wrist_angle",
            ),
            True,
            "<",
            0.5,
            "all",
        ),
    ),
}
FIELD = {"cabinet": "velocity", "chair": "effort", "wipe_wine": "velocity"}


def _names(task: str, spec: object) -> list[str]:
    if isinstance(spec, str):
        return [spec]
    joints = sorted(spec, key=JOINT_NAMES.index)  # type: ignore[arg-type]
    return [f"{j}.{FIELD[task]}" for j in joints]


@pytest.mark.parametrize("task", TASKS)
def test_shipped_rule_files_encode_table_1(task: str) -> None:
    rules = load_rules(RULES_DIR / f"{task}.toml")
    assert rules.task == task
    assert rules.description
    for side, (spec, use_abs, op, value, reduce) in zip((rules.start, rules.end), EXPECTED[task], strict=True):
        (leaf,) = side.leaves()
        assert isinstance(side.when, Leaf)
        assert [r.name for r in leaf.series] == _names(task, spec)
        assert (leaf.abs, leaf.op, leaf.value, leaf.reduce, leaf.smooth_frames) == (use_abs, op, value, reduce, 1)
    assert (rules.start.at, rules.start.hold_frames) == ("first", 10)
    assert (rules.end.at, rules.end.hold_frames, rules.end.gap_frames) == ("last_run", 1, 0)
    assert rules.start.offset_frames == rules.end.offset_frames == 0


def test_rules_metadata(tmp_path: Path) -> None:
    path = RULES_DIR / "cabinet.toml"
    rules = load_rules(path)
    assert rules.path == path and rules.name == "cabinet.toml"
    assert rules.content_hash == hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    assert rules.source("end") == f"rule cabinet.toml#{rules.content_hash} [end]"
    assert rules.signals_used() == {
        "base.linear",
        "left_shoulder.velocity",
        "left_elbow.velocity",
        "right_shoulder.velocity",
        "right_elbow.velocity",
    }
    assert rules.needs_base and rules.needs("base") and rules.needs("velocity")
    assert not rules.needs("effort") and not rules.needs("position") and not rules.needs("action")
    assert rules.start.needs_base and not rules.end.needs_base
    with pytest.raises(ValueError):
        rules.needs("speed")
    summary = rules.describe()
    assert "start: first of |base.linear| > 0.2 [hold 10 frames]" in summary
    assert "end: last_run of all |*_shoulder.velocity, *_elbow.velocity| < 0.4 (4 series)" in summary
    # A one-byte change changes the hash.
    copy = tmp_path / "cabinet.toml"
    copy.write_bytes(path.read_bytes() + b"\n")
    assert load_rules(copy).content_hash != rules.content_hash


def test_shrimp_needs_no_base() -> None:
    rules = load_rules(RULES_DIR / "shrimp.toml")
    assert not rules.needs_base and rules.needs("effort")


def test_nested_conditions_and_places(tmp_path: Path) -> None:
    path = tmp_path / "nested.toml"
    path.write_text(
        """
task = "nested_task_2"
[start]
at = "first"
hold_frames = 0
[start.when]
any = [
    { all = [
        { signal = "left_gripper.position", op = ">=", value = 1 },
        { not = { signal = "*_wrist_angle.velocity", abs = true, op = "<=", value = 0.1, reduce = "any" } },
        { signal = "base.angular", op = ">", value = 0.1 },
    ] },
    { signal = ["right_waist.action", "right_waist.action", "*_waist.action"], op = "<", value = -2, reduce = "all", smooth_frames = 3 },
]
[end]
when = { signal = "right_forearm_roll.velocity", op = "<", value = 0 }
at = "first_after_start"
min_duration_s = 0.5
offset_s = -0.1
gap_frames = 4
"""
    )
    rules = load_rules(path)
    when = rules.start.when
    assert isinstance(when, AnyOf) and when.place == "[start].when"
    inner = when.items[0]
    assert isinstance(inner, AllOf) and inner.place == "[start].when.any[0]"
    negated = inner.items[1]
    assert isinstance(negated, Not) and negated.item.place == "[start].when.any[0].all[1].not"
    wrist = negated.item
    assert isinstance(wrist, Leaf) and wrist.abs and wrist.reduce == "any"
    assert [r.name for r in wrist.series] == ["left_wrist_angle.velocity", "right_wrist_angle.velocity"]
    waist = when.items[1]
    assert isinstance(waist, Leaf)
    # Duplicates are dropped and series come in contract order.
    assert [r.name for r in waist.series] == ["left_waist.action", "right_waist.action"]
    assert waist.selection == ("right_waist.action", "right_waist.action", "*_waist.action")
    assert waist.smooth_frames == 3 and waist.value == -2.0
    assert [leaf.place for leaf in rules.start.leaves()] == [
        "[start].when.any[0].all[0]",
        "[start].when.any[0].all[1].not",
        "[start].when.any[0].all[2]",
        "[start].when.any[1]",
    ]
    assert rules.start.hold_frames == 1  # hold 0 means every true frame counts
    assert rules.end.min_duration_frames == 25
    assert rules.end.offset_frames == -5
    assert rules.end.gap_frames == 4
    assert rules.needs("action") and rules.needs("position") and rules.needs_base


def test_signal_refs_point_at_the_right_columns(tmp_path: Path) -> None:
    path = tmp_path / "r.toml"
    path.write_text(
        'task = "t"\n[start]\nwhen = { signal = "*", op = ">", value = 0, reduce = "any" }\nat = "first"\n'
        '[end]\nwhen = { signal = "right_gripper.effort", op = "<", value = 0 }\nat = "last_run"\n'
    )
    with pytest.raises(RulesError, match="selection mixes"):
        load_rules(path)
    path.write_text(path.read_text().replace('"*"', '"*.effort"'))
    leaf = load_rules(path).start.leaves()[0]
    assert [(r.array, r.column) for r in leaf.series] == [("effort", i) for i in range(14)]
    (ref,) = load_rules(path).end.leaves()[0].series
    assert (ref.array, ref.column, ref.kind) == ("effort", JOINT_NAMES.index("right_gripper"), "effort")


def test_signal_universe() -> None:
    assert len(ALL_SIGNALS) == 2 + 14 * 4
    assert ALL_SIGNALS[:2] == ("base.linear", "base.angular")
    assert "left_wrist_rotate.action" in ALL_SIGNALS
