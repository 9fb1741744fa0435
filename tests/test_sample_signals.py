"""The sample's scripted signals cross the Table 1 conditions exactly at the truth frames.

The conditions are written out here in plain numpy, straight from the task table (not taken
from the generator or any rules engine). Semantics: START = first frame of the first run of
>= HOLD frames; END = first frame of the final run that lasts to the last frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from mcaptools.contract import FPS, JOINT_NAMES, TASKS
from mcaptools.sample.signals import DEFAULT_FRAMES, EpisodeSignals, plan_set, script_episode

HOLD = 10
J = {n: i for i, n in enumerate(JOINT_NAMES)}
Cond = Callable[[EpisodeSignals], np.ndarray]


def _joints(*names: str) -> list[int]:
    return [J[f"{side}_{n}"] for side in ("left", "right") for n in names]


START: dict[str, Cond] = {
    "cabinet": lambda s: s.base[:, 0] > 0.2,
    "chair": lambda s: s.base[:, 1] > 0.3,
    "elevator": lambda s: s.base[:, 0] > 0.3,
    "shrimp": lambda s: s.effort[:, J["right_gripper"]] > 200,
    "wash_pan": lambda s: s.effort[:, J["left_gripper"]] > 150,
    "wipe_wine": lambda s: s.base[:, 0] > 0.25,
}
END: dict[str, Cond] = {
    "cabinet": lambda s: np.all(np.abs(s.qvel[:, _joints("shoulder", "elbow")]) < 0.4, axis=1),
    "chair": lambda s: (s.effort[:, J["left_gripper"]] < -500) | (s.effort[:, J["right_gripper"]] < -500),
    "elevator": lambda s: np.abs(s.base[:, 1]) < 0.3,
    "shrimp": lambda s: s.effort[:, J["left_gripper"]] < 600,
    "wash_pan": lambda s: s.effort[:, J["left_gripper"]] < 100,
    "wipe_wine": lambda s: np.all(np.abs(s.qvel[:, _joints("shoulder", "elbow", "wrist_angle")]) < 0.5, axis=1),
}


def first_held_run(mask: np.ndarray, hold: int = HOLD) -> int | None:
    run = 0
    for t, on in enumerate(mask):
        run = run + 1 if on else 0
        if run == hold:
            return t - hold + 1
    return None


def final_run_start(mask: np.ndarray) -> int | None:
    if not mask[-1]:
        return None
    off = np.flatnonzero(~mask)
    return int(off[-1]) + 1 if off.size else 0


def _episodes(task: str, frames: int, count: int = 6, no_end: tuple[int, ...] = ()) -> list[EpisodeSignals]:
    return [script_episode(p) for p in plan_set(task, count, frames, seed=3, no_end_episodes=no_end)]


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("frames", [120, 200, None, 1500])
def test_conditions_cross_exactly_at_truth(task: str, frames: int | None) -> None:
    n = frames or DEFAULT_FRAMES[task]
    for sig in _episodes(task, n):
        p = sig.plan
        start, end = START[task](sig), END[task](sig)
        assert first_held_run(start) == p.start, (task, n, p.index)
        assert start[p.start : p.start + HOLD].all()
        spikes = [(t.first, t.last) for t in sig.traps if t.kind == "start_spike"]
        clean = np.ones(p.start, bool)
        for a, b in spikes:
            clean[a : b + 1] = False
        assert not start[: p.start][clean].any(), "start condition true before the start outside the spike"
        assert final_run_start(end) == p.end, (task, n, p.index)
        assert not end[p.end - 1]
        assert end[p.end :].all()
        assert p.start >= math.ceil(0.08 * n) and n - p.end >= math.ceil(0.08 * n)


@pytest.mark.parametrize("task", TASKS)
def test_traps_are_where_the_truth_says(task: str) -> None:
    n = DEFAULT_FRAMES[task]
    sigs = _episodes(task, n)
    kinds_seen: set[str] = set()
    for sig in sigs:
        p = sig.plan
        start, end = START[task](sig), END[task](sig)
        for trap in sig.traps:
            kinds_seen.add(trap.kind)
            span = slice(trap.first, trap.last + 1)
            if trap.kind == "start_spike":
                assert 2 <= trap.last - trap.first + 1 <= 4
                assert trap.last <= p.start - 31
                assert start[span].all()
                assert not start[trap.first - 1] and not start[trap.last + 1]
            elif trap.kind == "mid_pause":
                assert p.start < trap.first and trap.last < p.end - 1
                assert end[span].all(), "end condition should hold during the pause"
                assert trap.last - trap.first + 1 >= 10
                assert not end[trap.last + 1 : p.end].all(), "the pause must not be the final run"
            elif trap.kind == "end_before_start":
                assert trap.first < p.start
                assert end[span].all()
            else:
                pytest.fail(f"unknown trap {trap.kind}")
        # Pattern documented in signals.py: spikes on even episodes, pauses on index % 3 != 1.
        assert any(t.kind == "start_spike" for t in sig.traps) == (p.index % 2 == 0)
        has_pause = any(t.kind == "mid_pause" for t in sig.traps)
        assert has_pause == (p.index % 3 != 1 or task == "elevator")
    # chair needs its grippers pushed open before the start: only on odd episodes.
    assert kinds_seen == {"start_spike", "mid_pause", "end_before_start"}


@pytest.mark.parametrize("task", TASKS)
def test_no_end_episodes_never_end(task: str) -> None:
    sigs = _episodes(task, 200, count=4, no_end=(1, 2))
    for sig in sigs:
        end = END[task](sig)
        if sig.plan.no_end:
            assert not end[-1]
            assert not end[sig.plan.end :].any()
            assert final_run_start(end) is None
        else:
            assert final_run_start(end) == sig.plan.end
        assert first_held_run(START[task](sig)) == sig.plan.start


@pytest.mark.parametrize("task", TASKS)
def test_sensor_realism(task: str) -> None:
    step = 2 * math.pi / 4096
    arm = [i for i, name in enumerate(JOINT_NAMES) if not name.endswith("gripper")]
    for sig in _episodes(task, DEFAULT_FRAMES[task], count=3):
        for arr in (sig.qpos, sig.qvel, sig.effort, sig.action, sig.base):
            assert arr.dtype == np.float32 and np.isfinite(arr).all()
        q = sig.qpos[:, arm].astype(np.float64)
        assert np.allclose(np.round(q / step) * step, q, atol=1e-5)
        assert np.allclose(np.round(sig.qvel.astype(np.float64) * 1000) / 1000, sig.qvel, atol=1e-5)
        assert np.array_equal(np.round(sig.effort), sig.effort)
        assert np.allclose(np.round(sig.base.astype(np.float64) * 1000) / 1000, sig.base, atol=1e-5)
        # qvel ~ d qpos / dt where the arm moves; idle noise is small and bounded.
        deriv = np.diff(q, axis=0) * FPS
        vel = sig.qvel[1:, arm].astype(np.float64)
        moving = np.abs(vel) > 0.3
        if moving.sum() > 20:
            assert np.median(np.abs(deriv[moving] - vel[moving])) < 0.15
        idle = slice(0, sig.plan.start)
        assert np.abs(sig.qvel[idle][:, arm]).max() < 0.05
        # action leads qpos by a few frames.
        errs = [np.abs(sig.action[: -k or None, arm] - sig.qpos[k:, arm]).mean() for k in range(6)]
        assert int(np.argmin(errs)) in (2, 3, 4)


def test_action_length_spread_over_a_default_set() -> None:
    for task in TASKS:
        lengths = [p.end - p.start for p in plan_set(task, 6, DEFAULT_FRAMES[task], seed=0)]
        assert (max(lengths) - min(lengths)) / max(lengths) >= 0.3, (task, lengths)
        frames = DEFAULT_FRAMES[task]
        assert all(0.44 * frames <= n <= 0.76 * frames for n in lengths)


def test_plans_are_deterministic() -> None:
    a = [script_episode(p) for p in plan_set("shrimp", 3, 150, seed=5)]
    b = [script_episode(p) for p in plan_set("shrimp", 3, 150, seed=5)]
    c = [script_episode(p) for p in plan_set("shrimp", 3, 150, seed=6)]
    for x, y in zip(a, b):
        assert np.array_equal(x.qpos, y.qpos) and np.array_equal(x.effort, y.effort)
        assert x.traps == y.traps
    assert not all(np.array_equal(x.qpos, z.qpos) for x, z in zip(a, c))
