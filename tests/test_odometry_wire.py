"""The vectorised Odometry wire codec: protobuf reads what it writes, it reads it back, and it
falls back to protobuf for other layouts."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from google.protobuf.timestamp_pb2 import Timestamp

from mcaptools.episode.jointstates import varint
from mcaptools.episode.odometry import BODY_FRAME_ID, FRAME_ID, decode_base, encode_base


def _ours(base: np.ndarray) -> list[bytes]:
    rows = encode_base(base)
    out = []
    for k in range(len(base)):
        ts = Timestamp(seconds=1_700_000_000 + k, nanos=20_000_000 * k).SerializeToString()
        out.append(b"\x0a" + varint(len(ts)) + ts + rows[k].tobytes())
    return out


def test_protobuf_reads_what_we_write_and_we_read_it_back() -> None:
    rng = np.random.default_rng(0)
    base = rng.standard_normal((40, 2)).astype(np.float32)
    base[3] = 0.0  # explicit zeros keep the layout; protobuf reads them as 0
    base[7, 1] = -0.0
    msgs = _ours(base)
    for k, m in enumerate(msgs):
        odo = Odometry.FromString(m)
        assert (odo.frame_id, odo.body_frame_id) == (FRAME_ID, BODY_FRAME_ID)
        assert odo.timestamp.seconds == 1_700_000_000 + k
        assert (odo.linear_velocity.x, odo.angular_velocity.z) == (float(base[k, 0]), float(base[k, 1]))
        assert odo.linear_velocity.y == odo.angular_velocity.x == 0.0
    np.testing.assert_array_equal(decode_base(msgs).astype(np.float32), base)


def test_other_layouts_fall_back_to_protobuf() -> None:
    base = np.array([[0.5, -0.25], [0.0, 0.3], [1.0, 0.0]])
    other = []
    for lin, ang in base:
        msg = Odometry(frame_id="world")  # another tool: other frame id, zeros left out
        msg.linear_velocity.x = lin
        msg.angular_velocity.z = ang
        other.append(msg.SerializeToString())
    np.testing.assert_array_equal(decode_base(other), base)
    tampered = [m.replace(b"base_link", b"base_lynx") for m in _ours(base)]
    np.testing.assert_array_equal(decode_base(tampered), base)
    assert decode_base([]).shape == (0, 2)
