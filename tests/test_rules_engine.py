"""Detection engine: the shipped rule files on hand-built signals, statuses, and each language feature."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from mcaptools.contract import JOINT_NAMES, TASKS, Signals
from mcaptools.errors import RulesError
from mcaptools.rules import load_overrides, load_rules
from mcaptools.rules.engine import (
    STATUS_END_NOT_AFTER_START,
    STATUS_NO_END,
    STATUS_NO_START,
    STATUS_OK,
    centred_moving_average,
    detect,
)

RULES_DIR = Path(__file__).resolve().parents[1] / "rules"
J = JOINT_NAMES.index


def make_signals(frames: int, *, base: bool = True) -> Signals:
    """All-zero signals (an idle robot) with the contract's shapes."""

    def zeros() -> np.ndarray:
        return np.zeros((frames, len(JOINT_NAMES)), np.float32)

    return Signals(
        position=zeros(),
        velocity=zeros(),
        effort=zeros(),
        action=zeros(),
        base=np.zeros((frames, 2), np.float32) if base else None,
    )


def write_rules(tmp_path: Path, text: str, name: str = "r.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- the six shipped rule files ------------------------------------------------
# Each scenario: idle before the start with a 1-frame spike and a 9-frame burst of the
# start condition (both shorter than the 10-frame hold), the end condition already true
# before the start, a mid-task pause where the end condition holds briefly, then idle.


def cabinet() -> tuple[Signals, int, int]:
    s = make_signals(1000)
    s.base[30, 0] = 0.5  # spike
    s.base[60:69, 0] = 0.5  # 9 frames: one short of the hold
    s.base[100:300, 0] = 0.5
    s.velocity[300:800, J("right_elbow")] = -1.0  # signed: only |v| says it moves
    s.velocity[300:601, J("left_shoulder")] = 0.8
    s.velocity[500:520, :] = 0.0  # mid-task pause: all still for 0.4 s
    return s, 100, 800


def chair() -> tuple[Signals, int, int]:
    s = make_signals(1000)
    s.base[20, 1] = 0.8
    s.base[150:350, 1] = -0.6  # turning clockwise
    s.effort[50:61, J("right_gripper")] = -600  # end condition true before the start
    s.effort[400:450, J("left_gripper")] = -800  # a mid-task grasp that lets go again
    s.effort[700:, J("left_gripper")] = -800
    s.effort[750:, J("right_gripper")] = -900
    return s, 150, 700


def elevator() -> tuple[Signals, int, int]:
    s = make_signals(1000)
    s.base[10, 0] = 0.9
    s.base[200:900, 0] = 0.5
    s.base[300:400, 1] = 0.8
    s.base[450:600, 1] = -0.8  # after a pause between turns
    return s, 200, 600


def shrimp() -> tuple[Signals, int, int]:
    s = make_signals(800)
    s.effort[40, J("right_gripper")] = 500
    s.effort[120:500, J("right_gripper")] = 400
    s.effort[200:600, J("left_gripper")] = 900
    s.effort[400:420, J("left_gripper")] = 300  # mid-task relax
    return s, 120, 600


def wash_pan() -> tuple[Signals, int, int]:
    s = make_signals(900)
    s.effort[50, J("left_gripper")] = 400
    s.effort[100:800, J("left_gripper")] = 300
    s.effort[400:410, J("left_gripper")] = 50  # regrip
    return s, 100, 800


def wipe_wine() -> tuple[Signals, int, int]:
    s = make_signals(1000)
    s.base[30, 0] = 0.9
    s.base[100:300, 0] = 0.4
    s.velocity[300:850, J("left_wrist_angle")] = 0.9  # the wrist alone keeps wiping at the end
    s.velocity[300:451, J("right_shoulder")] = -0.7
    s.velocity[500:530, :] = 0.0
    return s, 100, 850


SCENARIOS = {
    "cabinet": cabinet,
    "chair": chair,
    "elevator": elevator,
    "shrimp": shrimp,
    "wash_pan": wash_pan,
    "wipe_wine": wipe_wine,
}


def test_every_task_has_a_scenario() -> None:
    assert set(SCENARIOS) == set(TASKS)


@pytest.mark.parametrize("task", TASKS)
def test_shipped_rules_find_known_boundaries(task: str) -> None:
    rules = load_rules(RULES_DIR / f"{task}.toml")
    signals, start, end = SCENARIOS[task]()
    det = detect(rules, signals)
    assert (det.status, det.start_frame, det.end_frame) == (STATUS_OK, start, end)
    # The end condition already holds before the start, and the pre-start spike is not held.
    assert det.end.condition[: start - 1].any()
    assert det.start.condition[:start].any()
    assert not det.start.held[:start].any()
    assert det.start.held[start]
    assert det.end.held[end:].all() and not det.end.held[end - 1]
    assert det.start_source == f"rule {task}.toml#{rules.content_hash} [start]"


def test_cabinet_any_reading_would_end_mid_motion(tmp_path: Path) -> None:
    """Why cabinet says reduce = "all": with "any" one still joint makes the end hold always."""
    text = (RULES_DIR / "cabinet.toml").read_text().replace('reduce = "all"', 'reduce = "any"')
    signals, _, _ = cabinet()
    det = detect(load_rules(write_rules(tmp_path, text)), signals)
    assert det.end_frame == 0 and det.status == STATUS_END_NOT_AFTER_START


def test_cabinet_without_abs_misreads_negative_velocity(tmp_path: Path) -> None:
    text = (RULES_DIR / "cabinet.toml").read_text()
    text = text.replace('abs = true, op = "<", value = 0.4', 'op = "<", value = 0.4')
    signals, _, end = cabinet()
    det = detect(load_rules(write_rules(tmp_path, text)), signals)
    # right_elbow moves at -1.0 until 800; signed, -1.0 < 0.4 so only the left shoulder counts.
    assert det.end_frame == 601 != end


def test_chair_either_gripper_is_any(tmp_path: Path) -> None:
    signals, _, _ = chair()
    signals.effort[:, J("left_gripper")] = 0.0  # now only the right gripper grasps, from 750
    det = detect(load_rules(RULES_DIR / "chair.toml"), signals)
    assert (det.status, det.end_frame) == (STATUS_OK, 750)


# --- statuses -------------------------------------------------------------------


def test_never_firing_start() -> None:
    det = detect(load_rules(RULES_DIR / "cabinet.toml"), make_signals(500))
    assert det.status == STATUS_NO_START
    assert det.start_frame is None
    assert not det.start.held.any()


def test_never_firing_end() -> None:
    signals = make_signals(500)
    signals.base[50:100, 0] = 0.5
    signals.velocity[100:, J("left_elbow")] = 2.0  # still moving at the last frame
    det = detect(load_rules(RULES_DIR / "cabinet.toml"), signals)
    assert (det.status, det.start_frame, det.end_frame) == (STATUS_NO_END, 50, None)


def test_end_run_beginning_before_start_is_reported() -> None:
    signals = make_signals(500)
    signals.base[200:300, 0] = 0.5  # drives, never turns: |angular| < 0.3 from frame 0
    det = detect(load_rules(RULES_DIR / "elevator.toml"), signals)
    assert (det.status, det.start_frame, det.end_frame) == (STATUS_END_NOT_AFTER_START, 200, 0)


def test_empty_episode() -> None:
    det = detect(load_rules(RULES_DIR / "shrimp.toml"), make_signals(0))
    assert det.status == STATUS_NO_START and det.frame_count == 0


# --- an invented task: nothing task-specific lives in the engine ----------------

POUR_TEA = """
task = "pour_tea"
description = "invented: wrist rolled over while the right gripper squeezes"

[start]
when = { all = [
    { signal = "left_wrist_rotate.position", op = ">", value = 1.0 },
    { signal = "right_gripper.effort", op = "<", value = -50 },
] }
hold_frames = 5
at = "first"

[end]
when = { signal = "right_gripper.action", op = ">", value = 0.5 }
at = "first_after_start"
min_duration_s = 1.0
offset_s = 0.2
"""


def pour_tea_signals() -> Signals:
    s = make_signals(600)
    s.position[100:, J("left_wrist_rotate")] = 1.5
    s.effort[90:95, J("right_gripper")] = -80  # held 5 frames, but the wrist is not rolled yet
    s.effort[102:105, J("right_gripper")] = -80  # both true, but only 3 frames
    s.effort[110:400, J("right_gripper")] = -80
    s.action[120:131, J("right_gripper")] = 1.0  # before t_S + 1 s = 160
    s.action[150:171, J("right_gripper")] = 1.0  # running at 160 but began before: no onset
    s.action[200:261, J("right_gripper")] = 1.0
    return s


def test_invented_task(tmp_path: Path) -> None:
    rules = load_rules(write_rules(tmp_path, POUR_TEA, "pour_tea.toml"))
    assert rules.task == "pour_tea"
    assert rules.signals_used() == {
        "left_wrist_rotate.position",
        "right_gripper.effort",
        "right_gripper.action",
    }
    assert not rules.needs_base
    det = detect(rules, pour_tea_signals())
    assert (det.status, det.start_frame, det.end_frame) == (STATUS_OK, 110, 200 + 10)
    assert det.end.crossing == 200
    assert [t.leaf.place for t in det.start.leaves] == ["[start].when.all[0]", "[start].when.all[1]"]
    assert det.start.condition[102:105].all() and not det.start.held[102:105].any()


def test_first_after_start_without_start_is_no_start(tmp_path: Path) -> None:
    rules = load_rules(write_rules(tmp_path, POUR_TEA))
    signals = pour_tea_signals()
    signals.position[:] = 0.0
    det = detect(rules, signals)
    assert det.status == STATUS_NO_START and det.end_frame is None


def test_offset_is_clamped_into_the_recording(tmp_path: Path) -> None:
    rules = load_rules(write_rules(tmp_path, POUR_TEA.replace("offset_s = 0.2", "offset_s = 100.0")))
    det = detect(rules, pour_tea_signals())
    assert det.end_frame == 599 and det.end.crossing == 200
    text = POUR_TEA.replace('hold_frames = 5\nat = "first"', 'hold_frames = 5\nat = "first"\noffset_s = -10')
    det = detect(load_rules(write_rules(tmp_path, text)), pour_tea_signals())
    assert det.start_frame == 0 and det.start.crossing == 110


# --- single features -------------------------------------------------------------


def one_side_rules(tmp_path: Path, start: str, end: str = "") -> str:
    end = end or 'when = { signal = "left_gripper.effort", op = "<", value = 1e9 }\nat = "last_run"\n'
    return str(write_rules(tmp_path, f'task = "t"\n[start]\n{start}\n[end]\n{end}'))


def test_smoothing_is_a_centred_moving_average(tmp_path: Path) -> None:
    signals = make_signals(300)
    rng = np.random.default_rng(0)
    signals.base[:, 0] = rng.normal(size=300).astype(np.float32)
    signals.base[150:, 0] += 2.0
    rules = load_rules(
        one_side_rules(
            tmp_path, 'when = { signal = "base.linear", op = ">", value = 1.4, smooth_frames = 5 }\nat = "first"'
        )
    )
    values = detect(rules, signals).start.leaves[0].values[:, 0]
    x = signals.base[:, 0].astype(np.float64)
    expected = np.convolve(x, np.ones(5) / 5, mode="same")
    np.testing.assert_allclose(values[2:-2], expected[2:-2], rtol=1e-12)
    # Edges: the mean of the frames that exist, not a zero-padded mean.
    np.testing.assert_allclose(values[0], x[:3].mean())
    np.testing.assert_allclose(values[1], x[:4].mean())
    np.testing.assert_allclose(values[-1], x[-3:].mean())


def test_smoothing_shifts_a_step_crossing(tmp_path: Path) -> None:
    signals = make_signals(200)
    signals.base[100:, 0] = 1.0
    raw = 'when = { signal = "base.linear", op = ">", value = 0.7 }\nat = "first"'
    smooth = 'when = { signal = "base.linear", op = ">", value = 0.7, smooth_frames = 5 }\nat = "first"'
    assert detect(load_rules(one_side_rules(tmp_path, raw)), signals).start_frame == 100
    # MA5 of the step at frame 100 is 0.6 < 0.7, at 101 it is 0.8.
    assert detect(load_rules(one_side_rules(tmp_path, smooth)), signals).start_frame == 101


def test_centred_moving_average_keeps_nan_local() -> None:
    x = np.arange(20, dtype=np.float64)[:, None]
    x[10] = np.nan
    out = centred_moving_average(x, 3)
    assert np.isnan(out[9:12, 0]).all()
    assert np.isfinite(out[:9, 0]).all() and np.isfinite(out[12:, 0]).all()


def test_abs(tmp_path: Path) -> None:
    signals = make_signals(100)
    signals.base[40:, 0] = -0.5  # reversing
    signed = 'when = { signal = "base.linear", op = ">", value = 0.2 }\nat = "first"'
    absolute = 'when = { signal = "base.linear", abs = true, op = ">", value = 0.2 }\nat = "first"'
    assert detect(load_rules(one_side_rules(tmp_path, signed)), signals).status == STATUS_NO_START
    det = detect(load_rules(one_side_rules(tmp_path, absolute)), signals)
    assert det.start_frame == 40
    assert det.start.leaves[0].values[50, 0] == pytest.approx(0.5)


def test_reduce_any_all_and_combinators(tmp_path: Path) -> None:
    signals = make_signals(10)
    signals.effort[2:8, J("left_gripper")] = 10
    signals.effort[5:10, J("right_gripper")] = 10
    cases = {
        '{ signal = "*_gripper.effort", op = ">", value = 5, reduce = "any" }': range(2, 10),
        '{ signal = "*_gripper.effort", op = ">", value = 5, reduce = "all" }': range(5, 8),
        '{ any = [{ signal = "left_gripper.effort", op = ">", value = 5 }, '
        '{ signal = "right_gripper.effort", op = ">=", value = 10 }] }': range(2, 10),
        '{ all = [{ signal = "left_gripper.effort", op = ">", value = 5 }, '
        '{ signal = "right_gripper.effort", op = ">", value = 5 }] }': range(5, 8),
        '{ not = { signal = "left_gripper.effort", op = ">", value = 5 } }': [0, 1, 8, 9],
        '{ signal = "left_gripper.effort", op = "<=", value = 0 }': [0, 1, 8, 9],
        '{ signal = "left_gripper.effort", op = "<", value = 10 }': [0, 1, 8, 9],
    }
    for when, frames in cases.items():
        rules = load_rules(one_side_rules(tmp_path, f'when = {when}\nat = "first"'))
        got = np.flatnonzero(detect(rules, signals).start.condition).tolist()
        assert got == list(frames), when


def test_glob_and_list_selection(tmp_path: Path) -> None:
    signals = make_signals(50)
    for joint in JOINT_NAMES:
        signals.velocity[:, J(joint)] = 1.0
    signals.velocity[20:, J("right_wrist_rotate")] = 0.0
    left = 'when = { signal = "left_*.velocity", op = ">", value = 0.5, reduce = "all" }\nat = "first"'
    rules = load_rules(one_side_rules(tmp_path, left))
    assert [r.name for r in rules.start.leaves()[0].series] == [f"{j}.velocity" for j in JOINT_NAMES[:7]]
    assert detect(rules, signals).start.condition.all()
    every = (
        'when = { signal = ["left_*.velocity", "right_*.velocity"], op = ">", value = 0.5, '
        'reduce = "all" }\nat = "first"'
    )
    det = detect(load_rules(one_side_rules(tmp_path, every)), signals)
    assert det.start.leaves[0].values.shape == (50, 14)
    assert np.flatnonzero(det.start.condition).tolist() == list(range(20))


def test_hold_frames_and_hold_s_agree(tmp_path: Path) -> None:
    signals = make_signals(100)
    signals.base[10:19, 0] = 1.0  # 9 frames
    signals.base[30:40, 0] = 1.0  # 10 frames
    when = 'when = { signal = "base.linear", op = ">", value = 0.5 }\nat = "first"\n'
    for hold, expected in (("hold_s = 0.2", 30), ("hold_frames = 10", 30), ("hold_frames = 9", 10), ("", 10)):
        rules = load_rules(one_side_rules(tmp_path, when + hold))
        assert detect(rules, signals).start_frame == expected, hold
    assert load_rules(one_side_rules(tmp_path, when + "hold_s = 0.2")).start.hold_frames == 10


def test_gap_frames_bridges_short_gaps_in_last_run(tmp_path: Path) -> None:
    signals = make_signals(100)
    signals.base[10:, 0] = 1.0
    signals.base[60:63, 0] = 0.0  # 3-frame dropout
    end = 'when = { signal = "base.linear", op = ">", value = 0.5 }\nat = "last_run"\n'
    start = 'when = { signal = "base.linear", op = ">", value = 0.5 }\nat = "first"'
    assert detect(load_rules(one_side_rules(tmp_path, start, end)), signals).end_frame == 63
    assert detect(load_rules(one_side_rules(tmp_path, start, end + "gap_frames = 4")), signals).end_frame == 10
    assert detect(load_rules(one_side_rules(tmp_path, start, end + "gap_frames = 3")), signals).end_frame == 63


def test_last_run_needs_the_condition_at_the_last_frame(tmp_path: Path) -> None:
    signals = make_signals(100)
    signals.base[10:99, 0] = 1.0  # false at the very last frame
    start = 'when = { signal = "base.linear", op = ">", value = 0.5 }\nat = "first"'
    end = 'when = { signal = "base.linear", op = ">", value = 0.5 }\nat = "last_run"\ngap_frames = 50\n'
    assert detect(load_rules(one_side_rules(tmp_path, start, end)), signals).status == STATUS_NO_END


# --- errors and overrides --------------------------------------------------------


def test_base_missing_names_episode_and_rules() -> None:
    rules = load_rules(RULES_DIR / "cabinet.toml")
    signals, _, _ = cabinet()
    signals.base = None
    with pytest.raises(RulesError) as info:
        detect(rules, signals, episode="out/cabinet/episode_7.mcap")
    assert str(info.value) == (
        "out/cabinet/episode_7.mcap: episode has no base velocity (e.g. converted from the LeRobot copy), "
        f"but rules {rules.path} use base.linear; convert this episode from the raw HDF5 recordings, "
        "or set its start and end in an overrides file"
    )


def test_rules_without_base_run_on_episodes_without_base() -> None:
    signals, start, end = shrimp()
    signals.base = None
    det = detect(load_rules(RULES_DIR / "shrimp.toml"), signals)
    assert (det.start_frame, det.end_frame) == (start, end)


def test_override_on_base_side_lets_a_base_less_episode_through(tmp_path: Path) -> None:
    ov_path = write_rules(
        tmp_path,
        'task = "cabinet"\n[[episode]]\nepisode = 7\nstart_frame = 100\nreason = "no base in the LeRobot copy"\n',
        "cabinet.overrides.toml",
    )
    override = load_overrides(ov_path).for_episode(7)
    signals, _, end = cabinet()
    signals.base = None
    det = detect(load_rules(RULES_DIR / "cabinet.toml"), signals, episode="e7.mcap", override=override)
    assert det.start.skipped and det.start_frame is None
    assert (det.status, det.end_frame) == (STATUS_OK, end)


def test_misshapen_signals_are_reported() -> None:
    signals = make_signals(100)
    signals.effort = np.zeros((100, 13), np.float32)
    with pytest.raises(RulesError) as info:
        detect(load_rules(RULES_DIR / "shrimp.toml"), signals, episode="e.mcap")
    assert str(info.value) == (
        f"e.mcap: signal array 'effort' has shape (100, 13), expected (100, 14) (rules {RULES_DIR / 'shrimp.toml'})"
    )


def test_detection_is_fast() -> None:
    rules = load_rules(RULES_DIR / "wipe_wine.toml")
    signals = make_signals(1500)
    signals.base[100:300, 0] = 0.4
    signals.velocity[300:1200, :] = 0.9
    detect(rules, signals)
    best = min(_timed(rules, signals) for _ in range(20))
    assert best < 0.010, f"{best * 1e3:.2f} ms"


def _timed(rules: object, signals: Signals) -> float:
    t0 = time.perf_counter()
    detect(rules, signals)  # type: ignore[arg-type]
    return time.perf_counter() - t0


@pytest.mark.parametrize("task", TASKS)
def test_shipped_rules_agree_with_the_synthetic_sample(task: str) -> None:
    """The sample generator scripts Table 1 with its own boundaries, traps included (spikes,
    mid-task pauses, end condition before the start, an episode that never ends)."""
    sample = pytest.importorskip("mcaptools.sample.signals")
    rules = load_rules(RULES_DIR / f"{task}.toml")
    kinds: set[str] = set()
    for plan in sample.plan_set(task, 6, sample.DEFAULT_FRAMES[task], seed=11, no_end_episodes=(5,)):
        ep = sample.script_episode(plan)
        kinds |= {t.kind for t in ep.traps}
        signals = Signals(position=ep.qpos, velocity=ep.qvel, effort=ep.effort, action=ep.action, base=ep.base)
        det = detect(rules, signals)
        if plan.no_end:
            assert (det.status, det.start_frame) == (STATUS_NO_END, plan.start), plan
        else:
            assert (det.status, det.start_frame, det.end_frame) == (STATUS_OK, plan.start, plan.end), plan
    # the traps are in the set: a short spurious start spike while idle, a mid-task pause, and an
    # end condition that already holds before the start (moved here from test_annotate.py, which
    # ran the same check through generated files for each task)
    assert {"start_spike", "mid_pause", "end_before_start"} <= kinds, (task, kinds)
