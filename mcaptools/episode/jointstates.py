"""Vectorised wire encoding and decoding of foxglove.JointStates for the 14 contract joints.

Every message mcapprog writes has one layout: the timestamp field, then 14 JointState
entries (name, then the doubles present), so a frame's joints are a byte template with
doubles at fixed offsets. Encoding fills the template with numpy; decoding checks each
message against the template and reads the doubles back, and falls back to protobuf for
any message of another layout (e.g. written by another tool). Both are tested to agree
with protobuf itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

import numpy as np

from mcaptools import contract

# Why a byte template. Measured 2026-12-24 on the 2-core AMD EPYC VM (loaded), niced, on a
# 1500-frame sample episode (mcaptools.sample), medians of 7: both JointStates topics (/joint_states
# with three fields, /action with one) encoded with the template in 4.6 ms, with protobuf (a
# JointStates per frame, SerializeToString: the same bytes) in 35 ms; a whole convert of the
# episode took 0.31 s, so protobuf would be ~10 % of it.
FIELDS: tuple[str, ...] = ("position", "velocity", "effort")
_TAGS = {"position": 0x11, "velocity": 0x19, "effort": 0x29}  # fields 2, 3, 5; wire type 1 (64-bit)


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


@cache
def template(fields: tuple[str, ...]) -> tuple[bytes, tuple[tuple[int, int, int], ...]]:
    """(joints bytes with zero doubles, ((offset, field index, joint index), …))."""
    out = bytearray()
    slots: list[tuple[int, int, int]] = []
    for j, name in enumerate(contract.JOINT_NAMES):
        body = bytearray(b"\x0a" + varint(len(name)) + name.encode())
        offsets = []
        for c, f in enumerate(fields):
            body.append(_TAGS[f])
            offsets.append((len(body), c))
            body += b"\0" * 8
        prefix = b"\x12" + varint(len(body))
        base = len(out) + len(prefix)
        out += prefix + body
        slots.extend((base + off, c, j) for off, c in offsets)
    return bytes(out), tuple(slots)


def encode_joints(columns: Sequence[np.ndarray], fields: tuple[str, ...]) -> np.ndarray:
    """The repeated `joints` field of every frame, as a (T, L) uint8 array."""
    tmpl, slots = template(fields)
    n = len(columns[0])
    out = np.empty((n, len(tmpl)), np.uint8)
    out[:] = np.frombuffer(tmpl, np.uint8)
    for off, c, j in slots:
        out[:, off : off + 8] = columns[c][:, j].astype("<f8").view(np.uint8).reshape(n, 8)
    return out


def skip_timestamp(data: bytes) -> int:
    """Offset after a leading timestamp field (1), or -1 if the message does not start with one."""
    if not data or data[0] != 0x0A:
        return -1
    length, shift, i = 0, 0, 1
    while i < len(data):
        b = data[i]
        length |= (b & 0x7F) << shift
        i += 1
        if not b & 0x80:
            return i + length
        shift += 7
    return -1


def decode_joints(messages: Sequence[bytes], fields: tuple[str, ...]) -> np.ndarray | None:
    """(T, len(fields), 14) float64 if every message has mcapprog's layout, else None."""
    tmpl, slots = template(fields)
    rests = []
    for m in messages:
        k = skip_timestamp(m)
        if k < 0 or len(m) - k != len(tmpl):
            return None
        rests.append(m[k:])
    if not rests:
        return np.zeros((0, len(fields), contract.N_JOINTS))
    rows = np.frombuffer(b"".join(rests), np.uint8).reshape(len(rests), len(tmpl))
    mask = np.ones(len(tmpl), bool)
    for off, _, _ in slots:
        mask[off : off + 8] = False
    if not (rows[:, mask] == np.frombuffer(tmpl, np.uint8)[mask]).all():
        return None
    out = np.empty((len(rests), len(fields), contract.N_JOINTS))
    for off, c, j in slots:
        out[:, c, j] = np.ascontiguousarray(rows[:, off : off + 8]).view("<f8")[:, 0]
    return out
