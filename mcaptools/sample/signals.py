"""Per-task signal scripts for the synthetic Mobile ALOHA sample.

Each task's script makes the paper's Table 1 conditions cross at known frames:

    task       start condition                 end condition (final run to the last frame)
    cabinet    base linear > 0.2 m/s           |vel| < 0.4 for left/right shoulder and elbow
    chair      base angular > 0.3 rad/s        left or right gripper effort < -500 mA
    elevator   base linear > 0.3 m/s           |base angular| < 0.3 rad/s
    shrimp     right gripper effort > 200 mA   left gripper effort < 600 mA
    wash_pan   left gripper effort > 150 mA    left gripper effort < 100 mA
    wipe_wine  base linear > 0.25 m/s          |vel| < 0.5 for shoulders, elbows, wrist_angles

At `start` the clean start signal jumps across its threshold with a margin several times the
(bounded) noise and stays there for at least 10 frames; at `end` the end condition becomes true and
stays true to the last frame, while it is false on frame `end - 1`. Velocity-based conditions
are scripted as velocities (positions are their integral, so qvel is qpos' derivative); the
moving joints sweep in quadrature pairs (v1 = A r sin phi, v2 = A r cos phi), so max(|v1|, |v2|)
never drops below A r / sqrt(2) while the arm works.

Traps (see `Trap`), placed by episode index:
  start_spike       index % 2 == 0: a 2-4 frame spike of the start signal above its threshold,
                    >= 30 frames before the start (an odometry glitch / current transient).
  mid_pause         index % 3 != 1 (elevator: always, the base stands still while the arm
                    presses the button): ~0.5 s inside the action where the end condition holds.
  end_before_start  the end condition holds before the start. Inherent to every task (an idle
                    robot is still / holds nothing; cabinet and wipe_wine: also while the base
                    drives in) except chair, where it needs the idle grippers pushed open against
                    their stop: index % 2 == 1 there. wash_pan's spike briefly breaks it, so its
                    range starts after the spike.
Mid-task pauses: cabinet/wipe_wine the arms stop; chair the robot stops and one gripper re-grasps
(open at its stop); shrimp/wash_pan the arms stop and the end gripper lets go; elevator the base
stands still while the arm presses the button.

Sensors: clipped Gaussian noise (bounds: positions 2.5 Dynamixel steps, velocities 0.025 rad/s,
effort 18 mA, base 0.012), then quantisation (positions to 2*pi/4096, grippers to 0.001 of their
normalised range, velocities and base to 0.001, effort to integer mA). The crossings are exact
on the raw recorded values; an engine that smooths base_action first (the ACT loader's 5-tap
moving average) moves base-driven crossings by up to 2 frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mcaptools.contract import FPS, JOINT_NAMES, N_JOINTS, TASKS

POS_STEP = 2 * math.pi / 4096  # Dynamixel position resolution (rad)
VEL_STEP = 0.001  # rad/s
BASE_STEP = 0.001  # m/s and rad/s
GRIP_STEP = 0.001  # normalised gripper position (0 closed, 1 open)

# (sigma, bound) of the clipped Gaussian sensor noise.
POS_NOISE = (POS_STEP, 2.5 * POS_STEP)
VEL_NOISE = (0.008, 0.025)
EFFORT_NOISE = (6.0, 18.0)
BASE_NOISE = (0.004, 0.012)
GRIP_NOISE = (0.002, 0.006)

ACTION_LEAD = 3  # action t ~ qpos t+3: the leader arm is a few frames ahead of the follower
MIN_FRAMES = 100
SPIKE_GAP = 30  # the spike ends at least this many frames before the start
MIN_PRE_IDLE = 40  # room for the spike and the clean run before the start
MIN_POST_IDLE = 15

DEFAULT_FRAMES: dict[str, int] = {
    "cabinet": 400,
    "chair": 500,
    "elevator": 500,
    "shrimp": 500,
    "wash_pan": 300,
    "wipe_wine": 350,
}

CONDITION_TEXT: dict[str, tuple[str, str]] = {
    "cabinet": ("base linear velocity > 0.2", "|velocity| < 0.4 for all of left/right shoulder, elbow"),
    "chair": ("base angular velocity > 0.3", "left_gripper effort < -500 or right_gripper effort < -500"),
    "elevator": ("base linear velocity > 0.3", "|base angular velocity| < 0.3"),
    "shrimp": ("right_gripper effort > 200", "left_gripper effort < 600"),
    "wash_pan": ("left_gripper effort > 150", "left_gripper effort < 100"),
    "wipe_wine": (
        "base linear velocity > 0.25",
        "|velocity| < 0.5 for all of left/right shoulder, elbow, wrist_angle",
    ),
}

_J = {name: i for i, name in enumerate(JOINT_NAMES)}
LG, RG = _J["left_gripper"], _J["right_gripper"]
_GRIPPERS = (LG, RG)
_ARM_JOINTS = tuple(i for i in range(N_JOINTS) if i not in _GRIPPERS)

# Idle pose per arm (waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate).
_IDLE_ARM = np.array([0.0, -0.75, 0.95, 0.0, 0.55, 0.0])
GRIP_OPEN = 0.92
GRIP_CLOSE_FRAMES = 8


@dataclass(frozen=True)
class Trap:
    """A deliberate pitfall for naive segmenters, frames [first, last] inclusive."""

    kind: str  # "start_spike" | "mid_pause" | "end_before_start"
    first: int
    last: int
    note: str

    def to_json(self) -> dict[str, object]:
        return {"kind": self.kind, "first": self.first, "last": self.last, "note": self.note}


@dataclass(frozen=True)
class EpisodePlan:
    """Everything that decides one episode: boundaries, traps and the RNG seed."""

    task: str
    index: int
    frames: int
    start: int
    end: int
    spike: bool
    pause: bool
    early_end: bool
    no_end: bool
    seed: int
    hard: bool = False  # the learning benchmark's profile (see plan_set, scenes.SceneRenderer)


@dataclass
class SceneTrack:
    """Clean scene state per frame, for the renderer (no sensor noise, no glitches)."""

    joints: np.ndarray  # (T, 14) clean joint positions; grippers normalised
    work: np.ndarray  # (T,) manipulation progress 0..1, flat during pauses
    travel: np.ndarray  # (T,) metres driven forward
    yaw: np.ndarray  # (T,) base heading (rad)


@dataclass
class EpisodeSignals:
    """One episode's recorded signals (float32, as the recorder stores them) and its truth."""

    plan: EpisodePlan
    qpos: np.ndarray
    qvel: np.ndarray
    effort: np.ndarray
    action: np.ndarray
    base: np.ndarray  # (T, 2) linear m/s, angular rad/s
    scene: SceneTrack
    traps: list[Trap] = field(default_factory=list)


def plan_set(
    task: str,
    count: int,
    frames: int,
    seed: int,
    no_end_episodes: Sequence[int] = (),
    hard: bool = False,
) -> list[EpisodePlan]:
    """Boundaries and traps for a set: action lengths spread over [0.45 T, 0.75 T].

    hard: lengths spread over [0.25 T, 0.84 T] (3.4×), so that counting frames is as poor a guess
    as on real recordings (Average-Index whole MAE ≥ 10, cf. the paper's Table 2).
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
    if frames < MIN_FRAMES:
        raise ValueError(f"frames must be >= {MIN_FRAMES}, got {frames}")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rng = np.random.default_rng([seed, TASKS.index(task), 7919])
    pre_min = max(math.ceil(0.08 * frames), MIN_PRE_IDLE)
    post_min = max(math.ceil(0.08 * frames), MIN_POST_IDLE)
    longest = frames - pre_min - post_min
    lo, hi = (0.25, 0.84) if hard else (0.45, 0.75)
    fractions = np.linspace(lo, hi, count) if count > 1 else np.array([(lo + hi) / 2])
    fractions = rng.permutation(fractions)
    no_end = set(no_end_episodes)
    plans: list[EpisodePlan] = []
    for i, frac in enumerate(fractions):
        length = int(round(frac * frames + rng.uniform(-0.01, 0.01) * frames))
        length = max(min(length, longest), 45)
        start = pre_min + int(rng.integers(0, frames - length - pre_min - post_min + 1))
        plans.append(
            EpisodePlan(
                task=task,
                index=i,
                frames=frames,
                start=start,
                end=start + length,
                spike=i % 2 == 0,
                pause=i % 3 != 1 or task == "elevator",
                early_end=i % 2 == 1 if task == "chair" else True,
                no_end=i in no_end,
                seed=int(rng.integers(0, 2**31 - 1)),
                hard=hard,
            )
        )
    return plans


def _clipped_noise(rng: np.random.Generator, shape: tuple[int, ...], spec: tuple[float, float]) -> np.ndarray:
    sigma, bound = spec
    return np.clip(rng.normal(0.0, sigma, shape), -bound, bound)


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(x / step) * step


class _Script:
    """Clean signals under construction; the task functions fill them phase by phase."""

    def __init__(self, plan: EpisodePlan) -> None:
        self.plan = plan
        self.rng = np.random.default_rng(plan.seed)
        T = plan.frames
        self.T = T
        self.jvel = np.zeros((T, N_JOINTS))  # arm joint velocities (gripper columns unused)
        self.grip = np.full((T, 2), GRIP_OPEN + self.rng.uniform(-0.02, 0.02))
        self.grip_effort = np.zeros((T, 2))
        self.base = np.zeros((T, 2))
        self.sensor_base = np.zeros((T, 2))  # glitches the scene does not see
        self.sensor_effort = np.zeros((T, 2))
        self.work = np.zeros(T)
        self.traps: list[Trap] = []
        idle = _IDLE_ARM + self.rng.uniform(-0.06, 0.06, 6)
        self.pose0 = np.zeros(N_JOINTS)
        self.pose0[0:6] = idle
        self.pose0[7:13] = idle * np.array([-1, 1, 1, -1, 1, -1]) + self.rng.uniform(-0.03, 0.03, 6)
        for side in (0, 1):
            self.grip_effort[:, side] = self.rng.uniform(-60, 60)

    # --- building blocks ------------------------------------------------------
    def rate(self, n: int) -> np.ndarray:
        """A smooth random speed profile in [0.8, 1.35] (non-uniform pace per episode)."""
        t = np.arange(n) / FPS
        f1, f2 = self.rng.uniform(0.12, 0.45), self.rng.uniform(0.5, 1.1)
        p1, p2 = self.rng.uniform(0, 2 * math.pi, 2)
        r = 1 + 0.22 * np.sin(2 * math.pi * f1 * t + p1) + 0.1 * np.sin(2 * math.pi * f2 * t + p2)
        return np.clip(r, 0.8, 1.35)

    def pause_window(self, a: int, b: int, lo: float = 0.3, hi: float = 0.6) -> tuple[int, int]:
        """A ~0.5 s window inside [a, b), away from both ends."""
        n = b - a
        length = int(max(10, min(25, n // 4)))
        first = a + int(round(self.rng.uniform(lo, hi) * n))
        first = max(min(first, b - length - max(12, n // 6)), a + 2)
        return first, first + length

    def work_phase(
        self,
        a: int,
        b: int,
        pairs: Sequence[tuple[int, int, float]],
        drift: dict[int, float],
        pause: tuple[int, int] | None = None,
        extra: dict[int, float] | None = None,
    ) -> np.ndarray:
        """Arm motion over [a, b): quadrature sweeps (j1, j2, A) plus net drifts (rad).

        `extra` adds a sine sweep of amplitude A on single joints. The rate is zero during
        `pause`, so every joint is still there. Returns the rate profile.
        """
        r = self.rate(b - a)
        if pause is not None:
            r[pause[0] - a : pause[1] - a] = 0.0
        omega = self.rng.uniform(3.0, 4.5)
        phi = omega * np.cumsum(r) / FPS + self.rng.uniform(0, 2 * math.pi)
        for j1, j2, amp in pairs:
            sign = self.rng.choice([-1.0, 1.0])
            self.jvel[a:b, j1] += sign * amp * r * np.sin(phi)
            self.jvel[a:b, j2] += amp * r * np.cos(phi)
        for j, amp in (extra or {}).items():
            self.jvel[a:b, j] += amp * r * np.sin(0.5 * phi + 1.0)
        total = r.sum()
        for j, delta in drift.items():
            self.jvel[a:b, j] += delta * r / total * FPS
        self.work[a:b] = np.cumsum(r) / total
        self.work[b:] = 1.0
        return r

    def twitch(self, a: int, pair: tuple[int, int], amp: float) -> None:
        """Quadrature twitching from a to the last frame (the arm never settles)."""
        t = np.arange(self.T - a) / FPS
        phi = 2 * math.pi * 1.6 * t
        self.jvel[a:, pair[0]] += amp * np.sin(phi)
        self.jvel[a:, pair[1]] += amp * np.cos(phi)

    def drive(self, a: int, b: int, level: float, column: int = 0, ramp: int = 3) -> None:
        """Base velocity at `level` (+-12 % wobble) over [a, b), jumping on at a, ramping off."""
        n = b - a
        t = np.arange(n) / FPS
        wobble = 1 + 0.12 * np.sin(2 * math.pi * self.rng.uniform(0.3, 0.8) * t + self.rng.uniform(0, 6))
        v = level * wobble
        ramp = min(ramp, n - 1)
        if ramp > 0:
            v[-ramp:] *= np.linspace(1, 0, ramp + 2)[1:-1]
        self.base[a:b, column] = v

    def grip_close(self, side: int, at: int, level: float) -> None:
        """Gripper starts closing at `at` down to position `level` and stays there."""
        start = self.grip[at, side]
        n = min(GRIP_CLOSE_FRAMES, self.T - at)
        self.grip[at : at + n, side] = np.linspace(start, level, n + 1)[1:]
        self.grip[at + n :, side] = level

    def grip_open(self, side: int, done_at: int, level: float = GRIP_OPEN) -> None:
        """Gripper opens over the frames before `done_at`, fully open from `done_at`."""
        n = min(5, done_at)
        start = self.grip[done_at - n - 1, side]
        self.grip[done_at - n : done_at, side] = np.linspace(start, level, n + 1)[1:]
        self.grip[done_at:, side] = level

    def hold_effort(self, side: int, a: int, b: int, level: float, wobble: float = 30.0) -> None:
        """Gripper current around `level` (+- wobble) over [a, b)."""
        t = np.arange(b - a) / FPS
        w = wobble * np.sin(2 * math.pi * self.rng.uniform(0.2, 0.6) * t + self.rng.uniform(0, 6))
        self.grip_effort[a:b, side] = level + w

    def spike(self, column: str, index: int, threshold: float, height: float, note: str) -> None:
        """A 2-4 frame glitch above `threshold` in the idle period, >= SPIKE_GAP before start."""
        s = self.plan.start
        n = int(self.rng.integers(2, 5))
        last_max = s - SPIKE_GAP - 1
        first = int(self.rng.integers(5, last_max - n + 2))
        target = self.sensor_base if column == "base" else self.sensor_effort
        target[first : first + n, index] = threshold + height
        self.traps.append(Trap("start_spike", first, first + n - 1, note))

    def trap(self, kind: str, first: int, last: int, note: str) -> None:
        self.traps.append(Trap(kind, first, last, note))

    # --- assembly -------------------------------------------------------------
    def finish(self) -> EpisodeSignals:
        """Integrate, add noise, quantise, derive action and effort."""
        rng = self.rng
        T = self.T
        pos = self.pose0 + np.cumsum(self.jvel, axis=0) / FPS
        pos[:, LG] = self.grip[:, 0]
        pos[:, RG] = self.grip[:, 1]
        vel = self.jvel.copy()
        for side, j in enumerate(_GRIPPERS):
            vel[:, j] = np.diff(self.grip[:, side], prepend=self.grip[0, side]) * FPS

        qpos = _quantise(pos + _clipped_noise(rng, pos.shape, POS_NOISE), POS_STEP)
        for side, j in enumerate(_GRIPPERS):
            qpos[:, j] = _quantise(self.grip[:, side] + _clipped_noise(rng, (T,), GRIP_NOISE), GRIP_STEP)
        qvel = _quantise(vel + _clipped_noise(rng, vel.shape, VEL_NOISE), VEL_STEP)

        lead = np.minimum(np.arange(T) + ACTION_LEAD, T - 1)
        action = _quantise(pos[lead] + _clipped_noise(rng, pos.shape, (0.5 * POS_STEP, POS_STEP)), POS_STEP)
        for side, j in enumerate(_GRIPPERS):
            action[:, j] = _quantise(self.grip[lead, side], GRIP_STEP)

        # Arm currents: a gravity-like load that follows the pose, plus a velocity term.
        gain = rng.uniform(150, 350, N_JOINTS) * rng.choice([-1.0, 1.0], N_JOINTS)
        load = rng.uniform(-450, 450, N_JOINTS)
        eff = load + gain * (pos - self.pose0) + 40.0 * vel
        for side, j in enumerate(_GRIPPERS):
            eff[:, j] = self.grip_effort[:, side] + self.sensor_effort[:, side]
            nz = self.sensor_effort[:, side] != 0
            eff[nz, j] = self.sensor_effort[nz, side]
        effort = np.round(eff + _clipped_noise(rng, eff.shape, EFFORT_NOISE))

        base = self.base.copy()
        glitch = self.sensor_base != 0
        base[glitch] = self.sensor_base[glitch]
        base = _quantise(base + _clipped_noise(rng, base.shape, BASE_NOISE), BASE_STEP)

        travel = np.cumsum(self.base[:, 0]) / FPS
        yaw = np.cumsum(self.base[:, 1]) / FPS
        scene = SceneTrack(joints=pos, work=self.work, travel=travel, yaw=yaw)
        f32 = np.float32
        return EpisodeSignals(
            plan=self.plan,
            qpos=qpos.astype(f32),
            qvel=qvel.astype(f32),
            effort=effort.astype(f32),
            action=action.astype(f32),
            base=base.astype(f32),
            scene=scene,
            traps=sorted(self.traps, key=lambda tr: tr.first),
        )


# --- task scripts -------------------------------------------------------------
def _drive_then_arms(sc: _Script, threshold: float, joints: Sequence[int], amp: float, what: str) -> None:
    """cabinet / wipe_wine: drive to the workplace (start), then the arms work (end = arms still)."""
    p = sc.plan
    s, e = p.start, p.end
    length = e - s
    dd = max(14, int(round(sc.rng.uniform(0.15, 0.25) * length)))
    sc.drive(s, s + dd, threshold + sc.rng.uniform(0.16, 0.3))
    sc.base[s : s + dd, 1] = sc.rng.uniform(-0.05, 0.05)  # slight steering, below any rule
    a = s + dd
    pause = sc.pause_window(a, e) if p.pause else None
    right_sh, right_el = _J["right_shoulder"], _J["right_elbow"]
    extra = {_J["right_wrist_angle"]: 0.6} if _J["right_wrist_angle"] in joints else {}
    drift = {
        _J["left_waist"]: sc.rng.uniform(-0.4, 0.4),
        _J["left_shoulder"]: sc.rng.uniform(0.15, 0.35),
        _J["left_elbow"]: -sc.rng.uniform(0.1, 0.3),
        _J["right_waist"]: sc.rng.uniform(-0.5, 0.5),
        _J["right_forearm_roll"]: sc.rng.uniform(-0.4, 0.4),
        _J["right_wrist_rotate"]: sc.rng.uniform(-0.8, 0.8),
    }
    sc.work_phase(a, e, [(right_sh, right_el, amp)], drift, pause, extra)
    # The right gripper grabs the door / glass early on and lets go before the end.
    g = a + max(2, (e - a) // 8)
    sc.grip_close(1, g, sc.rng.uniform(0.25, 0.45))
    sc.hold_effort(1, g, e - 6, sc.rng.uniform(250, 450))
    sc.grip_open(1, e - 1)
    sc.grip_effort[e - 6 :, 1] = sc.rng.uniform(-80, 40)
    if pause is not None:
        sc.trap("mid_pause", pause[0], pause[1] - 1, f"{what}: arms still mid-task, the end condition holds")
    sc.trap("end_before_start", 0, a - 1, f"{what}: arms still while idle and while the base drives in")
    if p.spike:
        sc.spike("base", 0, threshold, sc.rng.uniform(0.08, 0.2), "base odometry glitch while idle")
    if p.no_end:
        sc.twitch(e, (right_sh, right_el), amp)


def _cabinet(sc: _Script) -> None:
    joints = [_J[f"{s}_{j}"] for s in ("left", "right") for j in ("shoulder", "elbow")]
    _drive_then_arms(sc, 0.2, joints, 1.0, "cabinet")


def _wipe_wine(sc: _Script) -> None:
    joints = [_J[f"{s}_{j}"] for s in ("left", "right") for j in ("shoulder", "elbow", "wrist_angle")]
    _drive_then_arms(sc, 0.25, joints, 1.3, "wipe_wine")


def _chair(sc: _Script) -> None:
    p = sc.plan
    s, e = p.start, p.end
    length = e - s
    if p.early_end:
        for side in (0, 1):  # idle grippers pushed open against their stop
            sc.grip_effort[:, side] = sc.rng.uniform(-720, -620)
            sc.grip[:, side] = 1.0
    dt = max(14, int(round(sc.rng.uniform(0.12, 0.2) * length)))
    sc.drive(s, s + dt, 0.3 + sc.rng.uniform(0.2, 0.35), column=1)
    a = s + dt
    g = a + max(4, (e - a) // 10)
    pause = sc.pause_window(g + GRIP_CLOSE_FRAMES, e, 0.1, 0.3) if p.pause else None
    r = sc.work_phase(
        a,
        e,
        [(_J["left_shoulder"], _J["left_elbow"], 0.4), (_J["right_shoulder"], _J["right_elbow"], 0.4)],
        {_J["left_waist"]: 0.3, _J["right_waist"]: -0.3, _J["left_wrist_angle"]: -0.3},
        pause,
    )
    for side in (0, 1):
        sc.grip_close(side, g, sc.rng.uniform(0.2, 0.4))
        sc.hold_effort(side, g, sc.T, sc.rng.uniform(300, 450))
        # Between the turn and the grasp the grippers move, off the stop.
        sc.grip_effort[s:g, side] = sc.rng.uniform(-200, -100)
    # Push the chair in: base drives forward with the arms' rate (still during the pause).
    push_a = (pause[1] if pause is not None else g + GRIP_CLOSE_FRAMES) + 2
    push_b = e - max(10, (e - a) // 6)
    if push_b - push_a > 8:
        sc.base[push_a:push_b, 0] = sc.rng.uniform(0.15, 0.3) * r[push_a - a : push_b - a]
    if pause is not None:
        side = int(sc.rng.integers(0, 2))
        sc.grip[pause[0] : pause[1], side] = 1.0
        sc.grip_effort[pause[0] : pause[1], side] = sc.rng.uniform(-760, -650)
        sc.trap("mid_pause", pause[0], pause[1] - 1, "chair: robot still, one gripper re-grasps (open at its stop)")
    if p.early_end:
        sc.trap("end_before_start", 0, s - 1, "chair: idle grippers pushed open against their stop")
    if p.spike:
        sc.spike("base", 1, 0.3, sc.rng.uniform(0.1, 0.25), "base odometry glitch (angular) while idle")
    if not p.no_end:
        for side in (0, 1):
            sc.grip_open(side, e, 1.0)
            sc.grip_effort[e - 6 : e, side] = sc.rng.uniform(-220, -120)  # opening, not at the stop yet
            sc.grip_effort[e:, side] = sc.rng.uniform(-780, -660)


def _elevator(sc: _Script) -> None:
    p = sc.plan
    s, e = p.start, p.end
    length = e - s
    d1 = max(14, int(round(sc.rng.uniform(0.18, 0.26) * length)))
    press = max(14, int(round(sc.rng.uniform(0.18, 0.25) * length)))
    turn = max(14, int(round(sc.rng.uniform(0.2, 0.28) * length)))
    a, b = s + d1, s + d1 + press
    c = e - turn
    sc.drive(s, a, 0.3 + sc.rng.uniform(0.16, 0.3))
    sc.work_phase(
        a,
        b,
        [(_J["right_shoulder"], _J["right_elbow"], 0.8)],
        {_J["right_waist"]: sc.rng.uniform(-0.3, 0.3), _J["right_wrist_angle"]: -0.3},
    )
    sc.drive(b, c, sc.rng.uniform(0.3, 0.45))
    sign = float(sc.rng.choice([-1.0, 1.0]))
    sc.drive(c, e, sign * (0.3 + sc.rng.uniform(0.22, 0.4)), column=1, ramp=0)
    if p.no_end:
        sc.drive(e, sc.T, sign * (0.3 + sc.rng.uniform(0.2, 0.3)), column=1, ramp=0)
    sc.trap("mid_pause", a, b - 1, "elevator: base still while the arm presses the button (|angular| < 0.3)")
    sc.trap("end_before_start", 0, s - 1, "elevator: idle base, no rotation")
    if p.spike:
        sc.spike("base", 0, 0.3, sc.rng.uniform(0.08, 0.2), "base odometry glitch while idle")


def _grasp_then_release(
    sc: _Script,
    start_side: int,
    start_thr: float,
    end_side: int,
    end_level: float,
    grasp_frac: float,
    what: str,
) -> None:
    """shrimp / wash_pan: a gripper current starts the action, the end gripper's release ends it."""
    p = sc.plan
    s, e = p.start, p.end
    for side in (0, 1):
        sc.grip_effort[:, side] = sc.rng.uniform(-10, 40)
    sc.grip_close(start_side, s, sc.rng.uniform(0.25, 0.4))
    sc.hold_effort(start_side, s, e, start_thr + sc.rng.uniform(180, 300))
    g = s + int(round(grasp_frac * (e - s)))
    if end_side != start_side:
        sc.grip_close(end_side, g, sc.rng.uniform(0.3, 0.45))
    sc.hold_effort(end_side, g, e, end_level + sc.rng.uniform(220, 350))
    lo = max(g + 15, s + 20)
    pause = sc.pause_window(lo, e - 10) if p.pause else None
    sc.work_phase(
        s,
        e,
        [(_J["right_shoulder"], _J["right_elbow"], 0.7)],
        {_J["left_waist"]: sc.rng.uniform(-0.3, 0.3), _J["left_wrist_angle"]: sc.rng.uniform(-0.4, 0.4)},
        pause,
        {_J["right_wrist_rotate"]: 0.8},
    )
    if pause is not None:
        sc.grip_effort[pause[0] : pause[1], end_side] = sc.rng.uniform(10, 60)
        sc.grip[pause[0] : pause[1], end_side] = sc.grip[pause[0] - 1, end_side] + 0.2
        sc.trap("mid_pause", pause[0], pause[1] - 1, f"{what}: arms still, the gripper lets go to re-grasp")
    first_idle = 0
    if p.spike:
        sc.spike("effort", start_side, start_thr, sc.rng.uniform(80, 160), "gripper current transient while idle")
        if start_side == end_side:  # the transient also breaks the end condition for a moment
            first_idle = sc.traps[-1].last + 1
    sc.trap("end_before_start", first_idle, s - 1, f"{what}: idle gripper holds nothing")
    if not p.no_end:
        for side in {start_side, end_side}:
            sc.grip_open(side, e)
            sc.grip_effort[e:, side] = sc.rng.uniform(-10, 40)
    else:  # never lets go: the end gripper keeps squeezing to the last frame
        sc.hold_effort(end_side, e, sc.T, end_level + sc.rng.uniform(220, 350))
        if start_side != end_side:
            sc.hold_effort(start_side, e, sc.T, start_thr + sc.rng.uniform(180, 300))


def _shrimp(sc: _Script) -> None:
    _grasp_then_release(sc, 1, 200.0, 0, 600.0, 0.12, "shrimp")


def _wash_pan(sc: _Script) -> None:
    _grasp_then_release(sc, 0, 150.0, 0, 100.0, 0.0, "wash_pan")


_SCRIPTS = {
    "cabinet": _cabinet,
    "chair": _chair,
    "elevator": _elevator,
    "shrimp": _shrimp,
    "wash_pan": _wash_pan,
    "wipe_wine": _wipe_wine,
}


def script_episode(plan: EpisodePlan) -> EpisodeSignals:
    """The recorded signals of one planned episode."""
    sc = _Script(plan)
    _SCRIPTS[plan.task](sc)
    return sc.finish()
