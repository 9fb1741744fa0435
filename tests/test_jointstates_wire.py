"""The vectorised JointStates wire codec agrees with protobuf, and falls back for other layouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from google.protobuf.timestamp_pb2 import Timestamp

from mcaptools import contract
from mcaptools.episode.jointstates import decode_joints, encode_joints, varint
from mcaptools.episode.reader import _joint_fields

FIELDS = ("position", "velocity", "effort")


def _proto(t: int, cols: list[np.ndarray], k: int, fields=FIELDS) -> bytes:
    joints = [
        JointState(name=n, **{f: float(cols[i][k, j]) for i, f in enumerate(fields)})
        for j, n in enumerate(contract.JOINT_NAMES)
    ]
    return JointStates(
        timestamp=Timestamp(seconds=1_700_000_000 + t, nanos=20_000_000 * t), joints=joints
    ).SerializeToString()


def test_encode_equals_protobuf_and_decodes_back() -> None:
    rng = np.random.default_rng(0)
    cols = [rng.standard_normal((30, 14)).astype(np.float32) for _ in FIELDS]
    rows = encode_joints(cols, FIELDS)
    msgs = []
    for k in range(30):
        ts = Timestamp(seconds=1_700_000_000 + k, nanos=20_000_000 * k).SerializeToString()
        msg = b"\x0a" + varint(len(ts)) + ts + rows[k].tobytes()
        assert msg == _proto(k, cols, k)
        msgs.append(msg)
    back = decode_joints(msgs, FIELDS)
    assert back is not None
    for i in range(3):
        np.testing.assert_array_equal(back[:, i].astype(np.float32), cols[i])


def test_other_layouts_fall_back_to_protobuf() -> None:
    rng = np.random.default_rng(1)
    cols = [rng.standard_normal((5, 14)) for _ in FIELDS]
    # another writer: joints in reverse order, and one without effort
    other = []
    for k in range(5):
        joints = [
            JointState(name=n, position=cols[0][k, j], velocity=cols[1][k, j], effort=cols[2][k, j])
            for j, n in enumerate(contract.JOINT_NAMES)
        ]
        other.append(JointStates(joints=joints[::-1]).SerializeToString())  # no timestamp
    assert decode_joints(other, FIELDS) is None
    pos, vel, eff = _joint_fields(Path("other.mcap"), "/joint_states", other, FIELDS)
    np.testing.assert_array_equal(pos, cols[0])
    np.testing.assert_array_equal(eff, cols[2])
    renamed = [_proto(k, cols, k).replace(b"left_elbow", b"left_elbox") for k in range(5)]
    assert decode_joints(renamed, FIELDS) is None
