"""Vectorised wire encoding and decoding of foxglove.Odometry for the base, and the base pose.

mcapprog writes one layout: the timestamp field, frame ids `odom` / `base_link`, the pose
(position x, y; orientation z, w) integrated from the velocities, and linear_velocity.x and
angular_velocity.z, all as explicit doubles (an explicit zero is valid protobuf; it keeps every
message the same length). So, as for the joint states, each message after its timestamp is a
byte template with doubles at fixed offsets; decoding also knows contract 1's layout (no pose)
and falls back to protobuf for any other. The same pose goes to `/tf` as a foxglove.FrameTransform
odom → base_link (`encode_transform`), so Foxglove's 3D panel shows the base drive.

The pose is dead reckoning of the recorded base velocities (v = linear m/s, ω = angular rad/s;
frame t's velocities held over [t, t+1), dt = 1/fps), second-order (midpoint heading):
    yaw_{t+1} = yaw_t + ω_t·dt
    x_{t+1}   = x_t + v_t·cos(yaw_t + ω_t·dt/2)·dt,   y_{t+1} = y_t + v_t·sin(yaw_t + ω_t·dt/2)·dt
starting at the origin (pose_0 = 0): the pose at frame t uses only velocities before t. It is
exact for constant-velocity arcs to O(dt³) per step; wheel slip is not modelled (drift grows
with distance, as with any odometry).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mcaptools.contract import FPS
from mcaptools.episode.jointstates import skip_timestamp

FRAME_ID = "odom"
BODY_FRAME_ID = "base_link"


def _dbl(field: int) -> bytes:
    """Tag of a double field, followed by 8 placeholder bytes."""
    return bytes([field << 3 | 1]) + b"\0" * 8


def _sub(field: int, body: bytes) -> bytes:
    return bytes([field << 3 | 2, len(body)]) + body


def _str(field: int, s: str) -> bytes:
    return _sub(field, s.encode())


# frame_id (2), body_frame_id (3), pose (4) {position (1) {x, y}, orientation (2) {z, w}},
# linear_velocity (5) {x (1)}, angular_velocity (6) {z (3)}
TEMPLATE = (
    _str(2, FRAME_ID) + _str(3, BODY_FRAME_ID)
    + _sub(4, _sub(1, _dbl(1) + _dbl(2)) + _sub(2, _dbl(3) + _dbl(4)))
    + _sub(5, _dbl(1)) + _sub(6, _dbl(3))
)
# Contract 1 (no pose): still read vectorised.
LEGACY_TEMPLATE = _str(2, FRAME_ID) + _str(3, BODY_FRAME_ID) + _sub(5, _dbl(1)) + _sub(6, _dbl(3))


def _offsets(template: bytes, anchors: Sequence[bytes]) -> list[int]:
    """Byte offsets of the doubles that follow each anchor, searched in order."""
    out, pos = [], 0
    for a in anchors:
        pos = template.index(a, pos) + len(a)
        out.append(pos)
        pos += 8
    return out


# x, y, qz, qw, linear, angular
_POSE_ANCHORS = (b"\x0a\x12\x09", b"\x11", b"\x12\x12\x19", b"\x21", b"\x2a\x09\x09", b"\x32\x09\x19")
_OFF = _offsets(TEMPLATE, _POSE_ANCHORS)
_LEGACY_OFF = _offsets(LEGACY_TEMPLATE, (b"\x2a\x09\x09", b"\x32\x09\x19"))

# foxglove.FrameTransform after its timestamp: parent_frame_id (2), child_frame_id (3),
# translation (4) {x, y}, rotation (5) {z, w}
TF_TEMPLATE = _str(2, FRAME_ID) + _str(3, BODY_FRAME_ID) + _sub(4, _dbl(1) + _dbl(2)) + _sub(5, _dbl(3) + _dbl(4))
_TF_OFF = _offsets(TF_TEMPLATE, (b"\x22\x12\x09", b"\x11", b"\x2a\x12\x19", b"\x21"))


def integrate_pose(base: np.ndarray, fps: int = FPS) -> np.ndarray:
    """(T, 3) float64 [x m, y m, yaw rad] in `odom` from (T, 2) [linear m/s, angular rad/s]."""
    v = np.asarray(base[:, 0], np.float64)
    w = np.asarray(base[:, 1], np.float64)
    dt = 1.0 / fps
    n = len(v)
    pose = np.zeros((n, 3))
    if n < 2:
        return pose
    yaw = np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
    mid = yaw[:-1] + w[:-1] * dt / 2
    pose[1:, 0] = np.cumsum(v[:-1] * np.cos(mid) * dt)
    pose[1:, 1] = np.cumsum(v[:-1] * np.sin(mid) * dt)
    pose[:, 2] = yaw
    return pose


def _pose_columns(base: np.ndarray, fps: int) -> list[np.ndarray]:
    """x, y, quaternion z, w of each frame's integrated pose."""
    pose = integrate_pose(base, fps)
    return [pose[:, 0], pose[:, 1], np.sin(pose[:, 2] / 2), np.cos(pose[:, 2] / 2)]


def _fill(template: bytes, offsets: Sequence[int], columns: Sequence[np.ndarray]) -> np.ndarray:
    n = len(columns[0])
    out = np.empty((n, len(template)), np.uint8)
    out[:] = np.frombuffer(template, np.uint8)
    for off, col in zip(offsets, columns):
        out[:, off : off + 8] = np.ascontiguousarray(col, "<f8").view(np.uint8).reshape(n, 8)
    return out


def encode_base(base: np.ndarray, fps: int = FPS) -> np.ndarray:
    """Each frame's Odometry fields after the timestamp, as a (T, L) uint8 array."""
    cols = _pose_columns(base, fps) + [base[:, 0], base[:, 1]]
    return _fill(TEMPLATE, _OFF, cols)


def encode_transform(base: np.ndarray, fps: int = FPS) -> np.ndarray:
    """Each frame's FrameTransform odom → base_link fields after the timestamp, (T, L) uint8."""
    return _fill(TF_TEMPLATE, _TF_OFF, _pose_columns(base, fps))


def _decode_template(rests: list[bytes], template: bytes, offsets: Sequence[int]) -> np.ndarray | None:
    if any(len(r) != len(template) for r in rests):
        return None
    rows = np.frombuffer(b"".join(rests), np.uint8).reshape(len(rests), len(template))
    mask = np.ones(len(template), bool)
    for off in offsets:
        mask[off : off + 8] = False
    if not (rows[:, mask] == np.frombuffer(template, np.uint8)[mask]).all():
        return None
    out = np.empty((len(rests), len(offsets)))
    for col, off in enumerate(offsets):
        out[:, col] = np.ascontiguousarray(rows[:, off : off + 8]).view("<f8")[:, 0]
    return out


def decode_odometry(messages: Sequence[bytes]) -> np.ndarray:
    """(T, 6) float64 [x, y, qz, qw, linear x, angular z]; pose columns 0 (qw 1) where a file has no pose."""
    rests = []
    for m in messages:
        k = skip_timestamp(m)
        if k < 0:
            return _decode_protobuf(messages)
        rests.append(m[k:])
    if not rests:
        return np.zeros((0, 6))
    full = _decode_template(rests, TEMPLATE, _OFF)
    if full is not None:
        return full
    legacy = _decode_template(rests, LEGACY_TEMPLATE, _LEGACY_OFF)
    if legacy is not None:
        out = np.zeros((len(rests), 6))
        out[:, 3] = 1.0
        out[:, 4:] = legacy
        return out
    return _decode_protobuf(messages)


def decode_base(messages: Sequence[bytes]) -> np.ndarray:
    """(T, 2) float64 [linear x, angular z]: vectorised for mcapprog's layouts, else protobuf."""
    return decode_odometry(messages)[:, 4:]


def _decode_protobuf(messages: Sequence[bytes]) -> np.ndarray:
    from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

    out = np.zeros((len(messages), 6))
    for i, data in enumerate(messages):
        o = Odometry.FromString(data)
        p, q = o.pose.position, o.pose.orientation
        out[i] = (p.x, p.y, q.z, q.w if o.HasField("pose") else 1.0, o.linear_velocity.x, o.angular_velocity.z)
    return out
