"""The base's Odometry and /tf messages: protobuf messages with the recorded velocities, the
integrated pose and the frame clock's timestamps; decoding reads other producers' layouts too."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

from mcaptools.episode.odometry import (
    BODY_FRAME_ID,
    FRAME_ID,
    decode_base,
    decode_odometry,
    encode_odometry,
    encode_transforms,
    integrate_pose,
)

TIMES = [1_700_000_000_000_000_000 + 20_000_000 * k for k in range(40)]


def test_protobuf_reads_what_we_write_and_we_read_it_back() -> None:
    rng = np.random.default_rng(0)
    base = rng.standard_normal((40, 2)).astype(np.float32)
    base[3] = 0.0  # zeros are left out on the wire; protobuf reads them as 0
    base[7, 1] = -0.0
    msgs = encode_odometry(base, TIMES)
    pose = integrate_pose(base)
    for k, m in enumerate(msgs):
        odo = Odometry.FromString(m)
        assert (odo.frame_id, odo.body_frame_id) == (FRAME_ID, BODY_FRAME_ID)
        assert odo.timestamp.seconds * 1_000_000_000 + odo.timestamp.nanos == TIMES[k]
        assert (odo.linear_velocity.x, odo.angular_velocity.z) == (float(base[k, 0]), float(base[k, 1]))
        assert odo.linear_velocity.y == odo.angular_velocity.x == 0.0
        assert (odo.pose.position.x, odo.pose.position.y) == (pose[k, 0], pose[k, 1])
        assert odo.pose.orientation.w == np.cos(pose[k, 2] / 2)
    np.testing.assert_array_equal(decode_base(msgs).astype(np.float32), base)
    np.testing.assert_array_equal(decode_odometry(msgs)[:, :2], pose[:, :2])
    tf = [FrameTransform.FromString(m) for m in encode_transforms(base, TIMES)]
    assert (tf[-1].parent_frame_id, tf[-1].child_frame_id) == (FRAME_ID, BODY_FRAME_ID)
    assert (tf[-1].translation.x, tf[-1].rotation.z) == (pose[-1, 0], np.sin(pose[-1, 2] / 2))


def test_other_layouts_read() -> None:
    base = np.array([[0.5, -0.25], [0.0, 0.3], [1.0, 0.0]])
    other = []
    for lin, ang in base:
        msg = Odometry(frame_id="world")  # another tool: other frame id, no pose
        msg.linear_velocity.x = lin
        msg.angular_velocity.z = ang
        other.append(msg.SerializeToString())
    np.testing.assert_array_equal(decode_base(other), base)
    assert (decode_odometry(other)[:, 3] == 1).all()
    assert decode_base([]).shape == (0, 2)
