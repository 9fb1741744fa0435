"""foxglove.Odometry messages for the base, the base pose, and the pose as /tf transforms.

Each frame's Odometry holds the timestamp, frame ids `odom` / `base_link`, the pose (position x, y;
orientation z, w) integrated from the velocities, and linear_velocity.x and angular_velocity.z.
The messages are built and parsed with the protobuf classes (foxglove-schemas-protobuf): a
hand-rolled vectorised codec saved ~12 ms of a ~1 s convert per episode, not worth its code.
Files without the pose (contract 1) read with identity orientation. The same pose goes to `/tf`
as a foxglove.FrameTransform odom → base_link (`encode_transforms`), so Foxglove's 3D panel
shows the base drive.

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

FRAME_ID = "odom"
BODY_FRAME_ID = "base_link"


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


def _pose_columns(base: np.ndarray, fps: int) -> np.ndarray:
    """(T, 4) x, y, quaternion z, w of each frame's integrated pose."""
    pose = integrate_pose(base, fps)
    return np.stack([pose[:, 0], pose[:, 1], np.sin(pose[:, 2] / 2), np.cos(pose[:, 2] / 2)], axis=1)


def _stamp(msg: object, ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(ns), 1_000_000_000)  # type: ignore[attr-defined]


def encode_odometry(base: np.ndarray, log_times: Sequence[int], fps: int = FPS) -> list[bytes]:
    """Each frame's serialised foxglove.Odometry (velocities and integrated pose)."""
    from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

    pose = _pose_columns(base, fps).tolist()
    vel = np.asarray(base, np.float64).tolist()
    out = []
    for t, (x, y, qz, qw), (lin, ang) in zip(log_times, pose, vel):
        msg = Odometry(frame_id=FRAME_ID, body_frame_id=BODY_FRAME_ID)
        _stamp(msg, t)
        msg.pose.position.x, msg.pose.position.y = x, y
        msg.pose.orientation.z, msg.pose.orientation.w = qz, qw
        msg.linear_velocity.x, msg.angular_velocity.z = lin, ang
        out.append(msg.SerializeToString())
    return out


def encode_transforms(base: np.ndarray, log_times: Sequence[int], fps: int = FPS) -> list[bytes]:
    """Each frame's serialised foxglove.FrameTransform odom → base_link (the integrated pose)."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    out = []
    for t, (x, y, qz, qw) in zip(log_times, _pose_columns(base, fps).tolist()):
        msg = FrameTransform(parent_frame_id=FRAME_ID, child_frame_id=BODY_FRAME_ID)
        _stamp(msg, t)
        msg.translation.x, msg.translation.y = x, y
        msg.rotation.z, msg.rotation.w = qz, qw
        out.append(msg.SerializeToString())
    return out


def decode_odometry(messages: Sequence[bytes]) -> np.ndarray:
    """(T, 6) float64 [x, y, qz, qw, linear x, angular z]; pose 0 (qw 1) where a file has no pose."""
    from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

    out = np.zeros((len(messages), 6))
    for i, data in enumerate(messages):
        o = Odometry.FromString(data)
        p, q = o.pose.position, o.pose.orientation
        out[i] = (p.x, p.y, q.z, q.w if o.HasField("pose") else 1.0, o.linear_velocity.x, o.angular_velocity.z)
    return out


def decode_base(messages: Sequence[bytes]) -> np.ndarray:
    """(T, 2) float64 [linear x, angular z]."""
    return decode_odometry(messages)[:, 4:]
