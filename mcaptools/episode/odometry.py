"""Vectorised wire encoding and decoding of foxglove.Odometry for the base velocity.

mcapprog writes one layout: the timestamp field, frame ids `odom` / `base_link`, and
linear_velocity.x and angular_velocity.z as explicit doubles (an explicit zero is valid
protobuf; it keeps every message the same length). So, as for the joint states, each
message after its timestamp is a byte template with two doubles at fixed offsets;
decoding falls back to protobuf for any other layout. Tested to agree with protobuf.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mcaptools.episode.jointstates import skip_timestamp

FRAME_ID = "odom"
BODY_FRAME_ID = "base_link"
# frame_id (2), body_frame_id (3), linear_velocity (5) {x (1)}, angular_velocity (6) {z (3)}
TEMPLATE = (
    b"\x12" + bytes([len(FRAME_ID)]) + FRAME_ID.encode()
    + b"\x1a" + bytes([len(BODY_FRAME_ID)]) + BODY_FRAME_ID.encode()
    + b"\x2a\x09\x09" + b"\0" * 8
    + b"\x32\x09\x19" + b"\0" * 8
)
_LINEAR = TEMPLATE.index(b"\x2a\x09\x09") + 3
_ANGULAR = TEMPLATE.index(b"\x32\x09\x19") + 3


def encode_base(base: np.ndarray) -> np.ndarray:
    """Each frame's Odometry fields after the timestamp, as a (T, L) uint8 array."""
    n = len(base)
    out = np.empty((n, len(TEMPLATE)), np.uint8)
    out[:] = np.frombuffer(TEMPLATE, np.uint8)
    for off, col in ((_LINEAR, 0), (_ANGULAR, 1)):
        out[:, off : off + 8] = base[:, col].astype("<f8").view(np.uint8).reshape(n, 8)
    return out


def decode_base(messages: Sequence[bytes]) -> np.ndarray:
    """(T, 2) float64 [linear x, angular z]: vectorised for mcapprog's layout, else protobuf."""
    rests = []
    for m in messages:
        k = skip_timestamp(m)
        if k < 0 or len(m) - k != len(TEMPLATE):
            return _decode_protobuf(messages)
        rests.append(m[k:])
    if not rests:
        return np.zeros((0, 2))
    rows = np.frombuffer(b"".join(rests), np.uint8).reshape(len(rests), len(TEMPLATE))
    mask = np.ones(len(TEMPLATE), bool)
    mask[_LINEAR : _LINEAR + 8] = mask[_ANGULAR : _ANGULAR + 8] = False
    if not (rows[:, mask] == np.frombuffer(TEMPLATE, np.uint8)[mask]).all():
        return _decode_protobuf(messages)
    out = np.empty((len(rests), 2))
    for off, col in ((_LINEAR, 0), (_ANGULAR, 1)):
        out[:, col] = np.ascontiguousarray(rows[:, off : off + 8]).view("<f8")[:, 0]
    return out


def _decode_protobuf(messages: Sequence[bytes]) -> np.ndarray:
    from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

    out = np.zeros((len(messages), 2))
    for i, data in enumerate(messages):
        odo = Odometry.FromString(data)
        out[i] = (odo.linear_velocity.x, odo.angular_velocity.z)
    return out
