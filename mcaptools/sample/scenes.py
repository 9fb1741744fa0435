"""Cheap synthetic camera views (480x640 RGB) whose content follows the episode's scene state.

The progress cues are object states (a cabinet door's angle, a pot's place, shrimp colour, dirt
spots, a spill's size, ...), the arms' link angles (from the clean joint positions) and the
view itself moving as the base drives or turns. Nothing is a drawn progress bar or a number.

Geometry is a toy pinhole model: world points (x lateral m, z height m, d depth m) project with
`_Cam`; the high camera's background is a prerendered panorama cropped by the base yaw, and the
wrist cameras are zoomed cameras placed near each gripper's focus point, moved by the arm's
joints. Everything random (colours, sizes, positions) is drawn once per episode from the seed.
Colours are RGB tuples and frames are RGB arrays (channel 0 = red).
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from mcaptools.contract import JOINT_NAMES
from mcaptools.sample.signals import SceneTrack

H, W = 480, 640
PANO_W = 2048  # panorama width for a full turn
PANO_F = PANO_W / (2 * math.pi)  # px per rad of yaw
FOCAL = 380.0  # px per metre at 1 m
HORIZON = 200
CAM_H = 1.0  # high camera height (m)
WRIST_MARGIN = 120  # extra texture around the wrist views, for joint-driven shifts

_J = {name: i for i, name in enumerate(JOINT_NAMES)}
Color = tuple[int, int, int]


def _smooth(x: float) -> float:
    """Smoothstep on [0, 1], clamped."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x)


def _seg(u: float, a: float, b: float) -> float:
    """Progress of u through [a, b], smoothed, 0 before and 1 after."""
    return _smooth((u - a) / (b - a))


@functools.lru_cache(maxsize=4096)
def _lerp_color(c0: Color, c1: Color, w: float) -> Color:
    return tuple(int(round(a + (b - a) * w)) for a, b in zip(c0, c1))  # type: ignore[return-value]


def _jitter(rng: np.random.Generator, c: Color, amount: int = 25) -> Color:
    """The colour, brighter or darker by up to `amount`, each channel tinted by up to amount/3."""
    shift = int(rng.integers(-amount, amount + 1))
    tint = rng.integers(-(amount // 3), amount // 3 + 1, 3)
    return tuple(int(np.clip(v + shift + k, 0, 255)) for v, k in zip(c, tint))  # type: ignore[return-value]


@dataclass(frozen=True)
class _Cam:
    """Pinhole camera: screen (u0, v0) looks at lateral xc, height zc; depths reduced by dcam."""

    f: float
    u0: float
    v0: float
    xc: float
    zc: float
    dcam: float

    def pt(self, x: float, z: float, d: float) -> tuple[int, int]:
        dd = max(d - self.dcam, 0.12)
        u = self.u0 + self.f * (x - self.xc) / dd
        v = self.v0 + self.f * (self.zc - z) / dd
        return int(min(max(u, -8000.0), 8000.0)), int(min(max(v, -8000.0), 8000.0))

    def scale(self, d: float) -> float:
        return self.f / max(d - self.dcam, 0.12)


def _texture(rng: np.random.Generator, h: int, w: int, base: Color, amp: float, blur: float) -> np.ndarray:
    """A flat colour with low-frequency noise (gives JPEGs of realistic size)."""
    noise = rng.normal(0.0, 1.0, (h, w)).astype(np.float32)
    noise = np.asarray(cv2.GaussianBlur(noise, (0, 0), blur), np.float32)
    noise *= amp / max(float(noise.std()), 1e-6)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    img += noise[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _quad(img: np.ndarray, pts: list[tuple[int, int]], color: Color) -> None:
    cv2.fillConvexPoly(img, np.array(pts, np.int32), color)


def _flat(img: np.ndarray, cam: _Cam, x0: float, x1: float, z: float, d0: float, d1: float, color: Color) -> None:
    """A horizontal rectangle (table top, counter, seat) at height z between depths d0 and d1."""
    _quad(img, [cam.pt(x0, z, d1), cam.pt(x1, z, d1), cam.pt(x1, z, d0), cam.pt(x0, z, d0)], color)


def _box_front(img: np.ndarray, cam: _Cam, x0: float, x1: float, z0: float, z1: float, d: float, color: Color) -> None:
    a, b = cam.pt(x0, z1, d), cam.pt(x1, z0, d)
    cv2.rectangle(img, a, b, color, -1)


# --- palettes per task ----------------------------------------------------------
_PALETTE: dict[str, dict[str, Color]] = {
    "cabinet": {"wall": (214, 198, 170), "floor": (150, 105, 70), "main": (235, 230, 220), "accent": (70, 120, 170)},
    "chair": {"wall": (190, 200, 212), "floor": (95, 105, 125), "main": (140, 95, 60), "accent": (40, 120, 90)},
    "elevator": {"wall": (225, 215, 195), "floor": (150, 150, 155), "main": (170, 175, 185), "accent": (240, 190, 60)},
    "shrimp": {"wall": (225, 235, 240), "floor": (60, 60, 66), "main": (35, 35, 38), "accent": (235, 235, 230)},
    "wash_pan": {"wall": (185, 215, 195), "floor": (120, 110, 100), "main": (160, 165, 172), "accent": (60, 60, 64)},
    "wipe_wine": {"wall": (220, 190, 160), "floor": (110, 80, 60), "main": (200, 165, 120), "accent": (120, 20, 40)},
}


def _noise_pool(seed: int, sigma: float, n: int = 6) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per-frame sensor noise, as (positive, negative) uint8 parts of a few Gaussian fields.

    Cycling a small pool costs ~0.2 ms a view; real cameras' noise is what makes real
    Mobile ALOHA JPEGs ~70 KB (σ≈32 gives ~60 KB at q50 here), so I/O benchmarks use it.
    """
    if sigma <= 0:
        return []
    rng = np.random.default_rng([seed, 0x401E])
    pool = []
    for _ in range(n):
        field = rng.normal(0.0, sigma, (H, W, 3)).astype(np.float32)
        pool.append((np.clip(field, 0, 255).astype(np.uint8), np.clip(-field, 0, 255).astype(np.uint8)))
    return pool


def _monotone_warp(rng: np.random.Generator, knots: int = 5, jitter: float = 0.04) -> tuple[np.ndarray, np.ndarray]:
    """A random increasing map of [0, 1] onto itself (piecewise linear through jittered knots)."""
    x = np.linspace(0.0, 1.0, knots + 2)
    y = x.copy()
    y[1:-1] += rng.uniform(-jitter, jitter, knots)
    return x, np.maximum.accumulate(np.clip(y, 0.0, 1.0))


def _exposure_track(rng: np.random.Generator, frames: int) -> np.ndarray:
    """Per-frame gain of one camera's auto-exposure: an episode level, slow drift and a few steps.

    Nothing in it follows the task: a random walk of slow sines plus steps at random frames.
    """
    t = np.arange(frames) / 50.0
    gain = np.full(frames, rng.uniform(0.85, 1.15))
    for _ in range(2):
        gain *= 1 + rng.uniform(0.02, 0.06) * np.sin(
            2 * math.pi * rng.uniform(0.05, 0.4) * t + rng.uniform(0, 2 * math.pi)
        )
    for at in rng.integers(0, frames, int(rng.integers(0, 4))):
        gain[at:] *= rng.uniform(0.92, 1.08)
    return np.clip(gain, 0.7, 1.35)


class SceneRenderer:
    """Renders the three camera views of one episode from its SceneTrack.

    hard (the learning benchmark's profile): one place per task (room, furniture, object shapes),
    with per-episode lighting, object placement and stopping distance; the objects follow the
    manipulation progress through a per-episode random monotone warp (each episode's door, pot, spill… move at their own pace,
    so no cue maps to progress the same way twice), and each camera has its own auto-exposure
    (episode-level gain, slow drift, sudden steps).
    """

    def __init__(self, task: str, track: SceneTrack, seed: int, sensor_noise: float = 0.0, hard: bool = False) -> None:
        self.task = task
        self.track = track
        self.hard = hard
        rng = np.random.default_rng([seed, 0x5CE4E])
        self.noise = _noise_pool(seed, sensor_noise)
        hard_rng = np.random.default_rng([seed, 0x4A4D])
        self.warp = _monotone_warp(hard_rng) if hard else None
        n = len(track.work)
        self.gain = [_exposure_track(hard_rng, n) for _ in range(3)] if hard else None
        # The place: in the hard profile one per task, as a task's recordings are made in one room
        # (only the lighting, where the objects stand and where the base stops change per
        # episode); otherwise one per episode.
        place = np.random.default_rng([zlib.crc32(task.encode()), 0x91ACE]) if hard else rng
        pal = {k: _jitter(place, v) for k, v in _PALETTE[task].items()}
        if hard:
            pal = {k: _jitter(rng, v, 6) for k, v in pal.items()}
        self.pal = pal
        self.arm_color: Color = _jitter(place, (55, 55, 60), 15)
        self.joint_color: Color = _jitter(place, (120, 120, 128), 15)
        self.travel_total = float(track.travel[-1])
        # Stationary tasks (shrimp, wash_pan) work close to the counter.
        self.d_final = float(rng.uniform(0.9, 1.3) if self.travel_total > 0.05 else rng.uniform(0.55, 0.75))
        self.yaw_ref = float(track.yaw[-1]) if task == "chair" else 0.0
        self.pano = self._panorama(place)
        self.pano_off = int(place.integers(0, PANO_W)) + (int(rng.integers(-40, 41)) if hard else 0)
        surface = pal["floor"] if task in ("chair", "elevator") else pal["main"]
        size = (H + 2 * WRIST_MARGIN, W + 2 * WRIST_MARGIN)
        self.wrist_bg = [_texture(place, *size, _jitter(place, surface, 20), 7.0, 4.0) for _ in range(2)]
        self.pose0 = track.joints[0].copy()
        self.obj = self._objects(place)
        if hard:
            self.obj["x"] = float(self.obj["x"]) + float(rng.uniform(-0.05, 0.05))

    # --- per-episode prerendering ------------------------------------------------
    def _panorama(self, rng: np.random.Generator) -> np.ndarray:
        wall = _texture(rng, HORIZON + 40, PANO_W, self.pal["wall"], 6.0, 3.0)
        floor = _texture(rng, H - HORIZON - 40, PANO_W, self.pal["floor"], 9.0, 2.0)
        pano = np.concatenate([wall, floor], axis=0)
        y_floor = HORIZON + 40
        cv2.rectangle(pano, (0, y_floor - 8), (PANO_W, y_floor), _jitter(rng, (90, 80, 70)), -1)
        for _ in range(int(rng.integers(5, 9))):  # doors, windows, posters along the walls
            x = int(rng.integers(0, PANO_W - 200))
            w = int(rng.integers(60, 200))
            y0 = int(rng.integers(20, 120))
            y1 = int(rng.integers(y0 + 40, y_floor - 10))
            r, g, b = (int(v) for v in rng.integers(40, 220, 3))
            c = _jitter(rng, (r, g, b), 0)
            cv2.rectangle(pano, (x, y0), (x + w, y1), c, -1)
            cv2.rectangle(pano, (x, y0), (x + w, y1), _jitter(rng, (60, 60, 60)), 3)
        for k in range(0, PANO_W, int(rng.integers(90, 160))):  # floor seams
            cv2.line(pano, (k, y_floor), (k + int(rng.integers(-60, 60)), H), _jitter(rng, self.pal["floor"], 40), 2)
        return np.concatenate([pano, pano[:, :W]], axis=1)  # wrap-around for any crop

    def _objects(self, rng: np.random.Generator) -> dict[str, Any]:
        u = rng.uniform
        o: dict[str, Any] = {"x": u(-0.15, 0.15)}
        t = self.task
        if t == "cabinet":
            o.update(
                w=u(0.6, 0.85),
                z0=u(0.25, 0.4),
                z1=u(1.0, 1.25),
                door=u(0.3, 0.4),
                open=u(1.1, 1.45),
                pot=_jitter(rng, self.pal["accent"], 60),
                pot_r=u(0.07, 0.1),
            )
        elif t == "chair":
            o.update(
                w=u(1.0, 1.4),
                top=u(0.7, 0.8),
                gap=u(0.45, 0.7),
                seat=u(0.4, 0.5),
                chair=tuple(int(v) for v in rng.integers(30, 230, 3)),
                cx=u(-0.2, 0.2),
            )
        elif t == "elevator":
            o.update(
                w=u(0.9, 1.2),
                h=u(2.0, 2.3),
                panel=u(0.7, 0.9),
                light=_jitter(rng, (255, 230, 120), 10),
                inner=_jitter(rng, (200, 190, 170)),
            )
        elif t == "shrimp":
            n = int(rng.integers(4, 8))
            o.update(
                r=u(0.16, 0.22),
                n=n,
                pieces=[(u(-0.6, 0.6), u(-0.5, 0.5), u(0, math.pi)) for _ in range(n)],
                raw=_jitter(rng, (205, 175, 175), 10),
                cooked=_jitter(rng, (240, 115, 55), 10),
                plate_x=u(0.35, 0.5),
            )
        elif t == "wash_pan":
            n = int(rng.integers(5, 10))
            o.update(
                r=u(0.14, 0.2),
                spots=[(u(-0.6, 0.6), u(-0.6, 0.6), u(0.05, 0.12), u(0.12, 0.85)) for _ in range(n)],
                dirt=_jitter(rng, (110, 80, 40), 20),
                rack_x=u(0.45, 0.6),
            )
        elif t == "wipe_wine":
            o.update(
                spill=u(0.1, 0.16),
                gx=u(-0.15, 0.05),
                side=u(0.3, 0.45),
                cloth=tuple(int(v) for v in rng.integers(60, 240, 3)),
            )
        return o

    # --- per-frame state -----------------------------------------------------------
    def _depth(self, t: int) -> float:
        return self.d_final + self.travel_total - float(self.track.travel[t])

    def render(self, t: int) -> list[np.ndarray]:
        """The frames of cam_high, cam_left_wrist, cam_right_wrist at frame t (RGB, uint8)."""
        q = self.track.joints[t]
        u = float(self.track.work[t])
        if self.warp is not None:
            u = float(np.interp(u, *self.warp))
        d = self._depth(t)
        yaw = float(self.track.yaw[t]) - self.yaw_ref
        off = int(round(self.pano_off - yaw * PANO_F)) % PANO_W
        high = np.ascontiguousarray(self.pano[:, off : off + W])
        cam = _Cam(FOCAL, W / 2 + yaw * PANO_F, HORIZON, 0.0, CAM_H, 0.0)
        self._floor_lines(high, t)
        self._draw_world(high, cam, u, d)
        self._draw_arm(high, q, 0)
        self._draw_arm(high, q, 1)
        views = [high, self._wrist(0, q, u, d), self._wrist(1, q, u, d)]
        if self.gain is not None:
            for i, img in enumerate(views):
                cv2.convertScaleAbs(img, dst=img, alpha=float(self.gain[i][t]))
        if self.noise:
            for i, img in enumerate(views):
                pos, neg = self.noise[(3 * t + i) % len(self.noise)]
                cv2.add(img, pos, dst=img)
                cv2.subtract(img, neg, dst=img)
        return views

    def _floor_lines(self, img: np.ndarray, t: int) -> None:
        """Cross seams on the floor that slide toward the camera as the base drives."""
        phase = float(self.track.travel[t]) % 0.5
        for k in range(1, 9):
            dist = 0.5 * k - phase + 0.3
            y = HORIZON + FOCAL * CAM_H / dist
            if HORIZON + 45 < y < H:
                cv2.line(img, (0, int(y)), (W, int(y)), _lerp_color(self.pal["floor"], (30, 30, 30), 0.35), 2)

    def _draw_arm(self, img: np.ndarray, q: np.ndarray, side: int) -> None:
        """Planar 3-link arm from the bottom edge; angles follow waist, shoulder, elbow, wrist."""
        base = 7 * side
        sgn = -1.0 if side == 0 else 1.0
        p0 = self.pose0
        root = np.array([W * (0.25 if side == 0 else 0.75), H + 30.0])
        a1 = -math.pi / 2 + sgn * 0.35 + 0.9 * (q[base] - p0[base]) - 0.9 * sgn * (q[base + 1] - p0[base + 1])
        a2 = a1 + sgn * (0.9 - 1.1 * (q[base + 2] - p0[base + 2]))
        a3 = a2 + sgn * (0.6 * (q[base + 4] - p0[base + 4]) - 0.4)
        # Reaching forward (shoulder down) foreshortens less: the upper link looks longer.
        lengths = (150.0 - 60.0 * float(q[base + 1] - p0[base + 1]), 130.0, 55.0)
        pts = [root]
        for ang, ln in zip((a1, a2, a3), lengths):
            pts.append(pts[-1] + ln * np.array([math.cos(ang), math.sin(ang)]))
        ip = [(int(p[0]), int(p[1])) for p in pts]
        for k, th in enumerate((30, 22, 15)):
            cv2.line(img, ip[k], ip[k + 1], self.arm_color, th)
            cv2.circle(img, ip[k + 1], th // 2 + 3, self.joint_color, -1)
        # Gripper fingers: spread follows the normalised gripper position.
        spread = 6 + 26 * float(np.clip(q[base + 6], 0, 1))
        tip = pts[-1]
        along = np.array([math.cos(a3), math.sin(a3)])
        perp = np.array([-along[1], along[0]])
        for s in (-1, 1):
            f0 = tip + s * spread * perp
            f1 = f0 + 34 * along
            cv2.line(img, (int(f0[0]), int(f0[1])), (int(f1[0]), int(f1[1])), self.arm_color, 9)

    def _wrist(self, side: int, q: np.ndarray, u: float, d: float) -> np.ndarray:
        """Close-up from one gripper: surface, the task object nearby, and the two fingers."""
        base = 7 * side
        p0 = self.pose0
        dx = q[base] - p0[base] + 0.5 * (q[base + 5] - p0[base + 5])
        dz = (q[base + 1] - p0[base + 1]) + 0.6 * (q[base + 4] - p0[base + 4])
        ox = int(np.clip(WRIST_MARGIN + 150 * dx, 0, 2 * WRIST_MARGIN))
        oy = int(np.clip(WRIST_MARGIN + 150 * dz, 0, 2 * WRIST_MARGIN))
        img = np.ascontiguousarray(self.wrist_bg[side][oy : oy + H, ox : ox + W])
        fx, fz, fd = self._focus(side, u, d)
        reach = 0.25 * (q[base + 2] - p0[base + 2]) - 0.2 * (q[base + 1] - p0[base + 1])
        cam = _Cam(FOCAL * 1.1, W / 2, H / 2, fx + 0.25 * dx, fz + 0.2 + 0.2 * dz, fd - 0.55 + 0.2 * reach)
        self._draw_world(img, cam, u, d)
        grip = float(np.clip(q[base + 6], 0, 1))
        gap = 40 + 200 * grip
        for s in (-1, 1):
            x_in = W / 2 + s * gap / 2
            x_out = x_in + s * 120
            pts = [(int(x_in), H), (int(x_in + s * 10), int(H - 190)), (int(x_out), int(H - 170)), (int(x_out), H)]
            _quad(img, pts, self.arm_color)
            cv2.line(img, pts[0], pts[1], self.joint_color, 4)
        return img

    # --- task worlds ---------------------------------------------------------------
    def _focus(self, side: int, u: float, d: float) -> tuple[float, float, float]:
        """The world point a wrist camera looks at (x, z, depth)."""
        o = self.obj
        x = float(o["x"])
        sgn = -1 if side == 0 else 1
        t = self.task
        if t == "cabinet":
            return x + sgn * 0.2, 0.75, d
        if t == "chair":
            return float(o["cx"]) + sgn * 0.2, 0.8, d - float(o["gap"]) * (1 - _seg(u, 0.1, 0.85))
        if t == "elevator":
            return (float(o["w"]) / 2 + 0.25 if side == 1 else -0.2), 1.1, d
        return x + sgn * 0.15, 0.85, d

    def _draw_world(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        getattr(self, f"_w_{self.task}")(img, cam, u, d)

    def _w_cabinet(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        o = self.obj
        x0 = float(o["x"]) - float(o["w"]) / 2
        x1 = x0 + float(o["w"])
        z0, z1 = float(o["z0"]), float(o["z1"])
        xm = x0 + float(o["door"]) + 0.02
        _box_front(img, cam, x0 - 0.03, x1 + 0.45, 0.0, z0, d - 0.05, _lerp_color(self.pal["main"], (0, 0, 0), 0.2))
        _flat(img, cam, x1, x1 + 0.45, 0.9, d + 0.4, d, _lerp_color(self.pal["main"], (90, 90, 90), 0.4))  # counter top
        _box_front(img, cam, x0, x1, z0, z1, d, self.pal["main"])
        _box_front(img, cam, x0 + 0.02, xm, z0 + 0.02, z1 - 0.02, d, (45, 35, 30))  # interior
        cv2.line(
            img,
            cam.pt(x0 + 0.02, (z0 + z1) / 2, d),
            cam.pt(xm, (z0 + z1) / 2, d),
            (120, 100, 80),
            max(2, int(cam.scale(d) * 0.02)),
        )
        # Door: open, hold, close. Pot: counter -> shelf while the door is open.
        ang = float(o["open"]) * (_seg(u, 0.0, 0.3) - _seg(u, 0.72, 1.0))
        move = _seg(u, 0.35, 0.68)
        in_x, in_z = (x0 + xm) / 2, (z0 + z1) / 2 + 0.01
        out_x, out_z = x1 + 0.22, 0.9
        px = out_x + (in_x - out_x) * move
        pz = out_z + (in_z - out_z) * move + 0.25 * math.sin(math.pi * move)
        pd = d + 0.1 * move
        inside = move >= 1.0
        if inside:
            self._pot(img, cam, px, pz, pd)
        w = xm - x0
        fx, fd = x0 + w * math.cos(ang), d - w * math.sin(ang)
        door_color = _lerp_color(self.pal["main"], (0, 0, 0), 0.1 + 0.15 * math.sin(ang))
        _quad(img, [cam.pt(x0, z1, d), cam.pt(fx, z1, fd), cam.pt(fx, z0, fd), cam.pt(x0, z0, d)], door_color)
        hx = x0 + (w - 0.05) * math.cos(ang)
        hd = d - (w - 0.05) * math.sin(ang)
        cv2.line(
            img,
            cam.pt(hx, z1 - 0.25, hd),
            cam.pt(hx, z1 - 0.4, hd),
            self.pal["accent"],
            max(3, int(cam.scale(hd) * 0.025)),
        )
        cv2.line(
            img,
            cam.pt(xm + 0.05, z1 - 0.25, d),
            cam.pt(xm + 0.05, z1 - 0.4, d),
            self.pal["accent"],
            max(3, int(cam.scale(d) * 0.025)),
        )
        if not inside:
            self._pot(img, cam, px, pz, pd)

    def _pot(self, img: np.ndarray, cam: _Cam, x: float, z: float, d: float) -> None:
        r = float(self.obj["pot_r"])
        c = self.obj["pot"]
        s = cam.scale(d)
        cv2.rectangle(img, cam.pt(x - r, z + 1.1 * r, d), cam.pt(x + r, z, d), c, -1)
        cx, cy = cam.pt(x, z + 1.1 * r, d)
        cv2.ellipse(
            img,
            (cx, cy),
            (max(1, int(r * s)), max(1, int(0.35 * r * s))),
            0,
            0,
            360,
            _lerp_color(c, (255, 255, 255), 0.3),
            -1,
        )
        cv2.line(
            img, cam.pt(x + r, z + 0.8 * r, d), cam.pt(x + 1.7 * r, z + 0.9 * r, d), (40, 40, 40), max(2, int(0.02 * s))
        )

    def _w_chair(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        o = self.obj
        x, w, top = float(o["x"]), float(o["w"]), float(o["top"])
        wood = self.pal["main"]
        dark = _lerp_color(wood, (0, 0, 0), 0.35)
        gap = float(o["gap"]) * (1 - _seg(u, 0.1, 0.85))
        cx, seat = float(o["cx"]), float(o["seat"])
        cd = d - gap - 0.1
        chair = o["chair"]
        cdark = _lerp_color(chair, (0, 0, 0), 0.4)
        for lx in (x - w / 2 + 0.05, x + w / 2 - 0.05):  # far table legs
            cv2.line(
                img, cam.pt(lx, 0.0, d + 0.7), cam.pt(lx, top, d + 0.7), dark, max(2, int(cam.scale(d + 0.7) * 0.05))
            )
        # Chair seat, legs and back; it slides under the table as it is pushed in.
        _flat(img, cam, cx - seat / 2, cx + seat / 2, 0.46, cd, cd + seat, chair)
        for lx in (cx - seat / 2 + 0.03, cx + seat / 2 - 0.03):
            cv2.line(img, cam.pt(lx, 0.0, cd), cam.pt(lx, 0.46, cd), cdark, max(2, int(cam.scale(cd) * 0.03)))
        _flat(img, cam, x - w / 2, x + w / 2, top, d, d + 0.8, wood)
        _box_front(img, cam, x - w / 2, x + w / 2, top - 0.05, top, d, dark)
        for lx in (x - w / 2 + 0.05, x + w / 2 - 0.05):  # near table legs
            cv2.line(img, cam.pt(lx, 0.0, d), cam.pt(lx, top - 0.05, d), dark, max(2, int(cam.scale(d) * 0.05)))
        _box_front(img, cam, cx - seat / 2, cx + seat / 2, 0.55, 0.95, cd - 0.02, cdark)
        _box_front(img, cam, cx - seat / 2 + 0.04, cx + seat / 2 - 0.04, 0.6, 0.9, cd - 0.02, chair)

    def _w_elevator(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        o = self.obj
        x, w, h = float(o["x"]), float(o["w"]), float(o["h"])
        steel = self.pal["main"]
        frame = _lerp_color(steel, (0, 0, 0), 0.3)
        _box_front(img, cam, x - w / 2 - 0.12, x + w / 2 + 0.12, 0.0, h + 0.12, d, frame)
        _box_front(img, cam, x - w / 2, x + w / 2, 0.0, h, d + 1.4, o["inner"])
        _box_front(
            img, cam, x - w / 2 + 0.1, x + w / 2 - 0.1, 0.9, 1.0, d + 1.4, _lerp_color(o["inner"], (0, 0, 0), 0.3)
        )
        opened = _seg(u, 0.55, 1.0) * (w / 2)
        _box_front(img, cam, x - w / 2, x - opened, 0.0, h, d, steel)
        _box_front(img, cam, x + opened, x + w / 2, 0.0, h, d, steel)
        cv2.line(img, cam.pt(x - opened, 0.0, d), cam.pt(x - opened, h, d), frame, 2)
        cv2.line(img, cam.pt(x + opened, 0.0, d), cam.pt(x + opened, h, d), frame, 2)
        px = x + w / 2 + 0.25
        _box_front(img, cam, px - 0.06, px + 0.06, float(o["panel"]) + 0.2, float(o["panel"]) + 0.45, d, frame)
        lit = o["light"] if u >= 0.5 else (90, 90, 95)
        cx, cy = cam.pt(px, float(o["panel"]) + 0.32, d)
        cv2.circle(img, (cx, cy), max(2, int(cam.scale(d) * 0.03)), lit, -1)

    def _w_shrimp(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        o = self.obj
        x, r = float(o["x"]), float(o["r"])
        counter = self.pal["floor"]
        _flat(img, cam, -1.5, 1.5, 0.9, d - 0.3, d + 1.0, counter)
        _flat(img, cam, x - 0.35, x + 0.35, 0.9, d - 0.05, d + 0.5, (25, 25, 28))
        pc = cam.pt(x, 0.92, d + 0.22)
        s = cam.scale(d + 0.22)
        cv2.ellipse(img, pc, (max(2, int(r * s * 1.25)), max(2, int(r * s * 0.55))), 0, 0, 360, self.pal["main"], -1)
        cv2.line(
            img,
            cam.pt(x - r * 1.2, 0.93, d + 0.22),
            cam.pt(x - r * 2.6, 0.95, d + 0.15),
            (20, 20, 20),
            max(2, int(0.03 * s)),
        )
        plate_x = float(o["plate_x"])
        plc = cam.pt(plate_x, 0.91, d + 0.22)
        cv2.ellipse(img, plc, (max(2, int(0.13 * s)), max(2, int(0.06 * s))), 0, 0, 360, self.pal["accent"], -1)
        n = int(o["n"])
        cook = _seg(u, 0.0, 0.6)
        col = _lerp_color(o["raw"], o["cooked"], cook)
        for k, (px, pz, rot) in enumerate(o["pieces"]):
            flipped = u > 0.25 + 0.4 * (k + 1) / (n + 1)
            served = _seg(u, 0.78 + 0.18 * k / n, 0.8 + 0.18 * (k + 1) / n)
            sx = (x + px * r) * (1 - served) + (plate_x + 0.06 * px) * served
            sz = 0.94 + 0.08 * math.sin(math.pi * served)
            c = cam.pt(sx, sz, d + 0.22 + 0.1 * pz * r)
            axes = (max(1, int(0.035 * s)), max(1, int(0.015 * s)))
            ang = math.degrees(rot) + (180 if flipped else 0)
            cv2.ellipse(img, c, axes, ang, 20, 300, col, -1)
            if flipped:  # the seared side shows
                cv2.ellipse(
                    img,
                    c,
                    (max(1, axes[0] // 2), max(1, axes[1] // 2)),
                    ang,
                    0,
                    360,
                    _lerp_color(col, (120, 50, 20), 0.5),
                    -1,
                )

    def _w_wash_pan(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        o = self.obj
        x, r = float(o["x"]), float(o["r"])
        steel = self.pal["main"]
        _flat(img, cam, -1.5, 1.5, 0.9, d - 0.3, d + 1.0, _lerp_color(self.pal["floor"], (255, 255, 255), 0.2))
        _flat(img, cam, x - 0.3, x + 0.3, 0.9, d - 0.05, d + 0.5, steel)
        _flat(img, cam, x - 0.26, x + 0.26, 0.9, d, d + 0.46, _lerp_color(steel, (0, 0, 0), 0.3))
        rack_x = float(o["rack_x"])
        for k in range(5):
            cv2.line(
                img,
                cam.pt(rack_x - 0.12 + 0.06 * k, 0.9, d + 0.3),
                cam.pt(rack_x - 0.12 + 0.06 * k, 1.1, d + 0.3),
                (200, 200, 205),
                3,
            )
        # Hard profile: the pan stands on the rack before and after (lifted into the sink in the first
        # 14 % of the work, put back in the last 14 %), and its inside (the dirt, its shade) shows only
        # while it lies in the sink, where the tap runs: the first frames of the action look like its
        # last ones (the real task's start, misread as its middle or end by a model that reads one
        # frame); only the way the pan moves next tells them apart.
        hard = self.hard
        in_sink = (0.14 < u < 0.86) if hard else (0.0 < u < 1.0)
        if in_sink:  # tap running while washing
            cv2.line(
                img,
                cam.pt(x, 1.25, d + 0.4),
                cam.pt(x, 0.9, d + 0.25),
                (150, 190, 240),
                max(2, int(cam.scale(d) * 0.015)),
            )
        moved = _seg(u, 0.86, 1.0) + (1.0 - _seg(u, 0.0, 0.14) if hard else 0.0)
        px = x + (rack_x - x) * moved
        pz = 0.9 + 0.25 * math.sin(math.pi * moved)
        pc = cam.pt(px, pz, d + 0.22)
        s = cam.scale(d + 0.22)
        washed = 0.5 * _seg(u, 0.1, 0.85)
        shade = _lerp_color(self.pal["accent"], (175, 175, 185), washed if in_sink or not hard else 0.25)
        axes = (max(2, int(r * s)), max(2, int(r * s * (0.45 + 0.5 * moved))))
        cv2.ellipse(img, pc, axes, 0, 0, 360, shade, -1)
        cv2.line(
            img,
            cam.pt(px - r, pz, d + 0.22),
            cam.pt(px - 2.4 * r, pz + 0.02, d + 0.15),
            (30, 30, 30),
            max(2, int(0.03 * s)),
        )
        for sx, sz, sr, gone in o["spots"]:
            if u < gone and (in_sink or not hard):  # each spot is scrubbed off at its own moment
                c = (pc[0] + int(sx * axes[0] * 0.8), pc[1] + int(sz * axes[1] * 0.8))
                cv2.circle(img, c, max(1, int(sr * r * s * 1.5)), o["dirt"], -1)

    def _w_wipe_wine(self, img: np.ndarray, cam: _Cam, u: float, d: float) -> None:
        o = self.obj
        x = float(o["x"])
        wood = self.pal["main"]
        _flat(img, cam, x - 0.8, x + 0.8, 0.75, d, d + 0.9, wood)
        _box_front(img, cam, x - 0.8, x + 0.8, 0.0, 0.75, d, _lerp_color(wood, (0, 0, 0), 0.3))
        spot = (x + float(o["gx"]), d + 0.35)
        s = cam.scale(spot[1])
        left = 1 - _seg(u, 0.2, 0.8)
        if left > 0:
            c = cam.pt(spot[0], 0.75, spot[1])
            r = float(o["spill"]) * left
            cv2.ellipse(img, c, (max(1, int(r * s)), max(1, int(0.45 * r * s))), 15, 0, 360, self.pal["accent"], -1)
        wipe = _seg(u, 0.2, 0.8)
        if 0 < wipe < 1:  # the cloth sweeps over the spill
            cx = spot[0] + 0.08 * math.sin(30 * wipe)
            c = cam.pt(cx, 0.76, spot[1])
            cv2.rectangle(
                img,
                (c[0] - int(0.06 * s), c[1] - int(0.025 * s)),
                (c[0] + int(0.06 * s), c[1] + int(0.025 * s)),
                o["cloth"],
                -1,
            )
        # The glass is lifted aside before wiping and put back after.
        away = _seg(u, 0.0, 0.18) - _seg(u, 0.82, 1.0)
        gx = spot[0] - float(o["side"]) * away
        gz = 0.75 + 0.12 * math.sin(math.pi * away)
        self._glass(img, cam, gx, gz, spot[1])

    def _glass(self, img: np.ndarray, cam: _Cam, x: float, z: float, d: float) -> None:
        glass = (225, 235, 240)
        cv2.line(img, cam.pt(x - 0.035, z, d), cam.pt(x + 0.035, z, d), glass, max(2, int(cam.scale(d) * 0.01)))
        cv2.line(img, cam.pt(x, z, d), cam.pt(x, z + 0.1, d), glass, max(1, int(cam.scale(d) * 0.008)))
        bowl = [cam.pt(x - 0.045, z + 0.2, d), cam.pt(x + 0.045, z + 0.2, d), cam.pt(x, z + 0.1, d)]
        _quad(img, bowl, glass)
        wine = [cam.pt(x - 0.025, z + 0.15, d), cam.pt(x + 0.025, z + 0.15, d), cam.pt(x, z + 0.11, d)]
        _quad(img, wine, self.pal["accent"])
