"""The wire format: round trips, and every kind of bad payload refused with a reason."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from atlas_cueing.messages import (
    HEADER,
    ActuatorCommand,
    DecodeError,
    Header,
    MotionCommand,
    SequenceGate,
    VehicleState,
    decode_any,
)

H = Header("atlas1", 0xDEADBEEF, 42, 1_700_000_000_123_456_789)
finite = st.floats(-1e6, 1e6, allow_nan=False)


def vehicle() -> VehicleState:
    return VehicleState(H, 12.5, (0.1, -0.2, -9.80665), (0.01, 0.02, 0.03), (1.0, 0.0, 0.0, 0.0))


def motion(n: int = 3) -> MotionCommand:
    return MotionCommand(H, 41, 1_700_000_000_000_000_000, 3.25, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6), (0.7, 0.8, 0.9),
                         (1.0, 0.0, 0.0, 0.0), (0.01, 0.02, 0.03), (0.1, 0.2, 0.3), 5, tuple(np.arange(n) * 1.5))


def actuator(n: int = 3) -> ActuatorCommand:
    return ActuatorCommand(H, 41, 7, 3.25, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6), (0.7, 0.8, 0.9), 0,
                           tuple(np.arange(n) * 1.0), tuple(np.arange(n) * -2.0))


def test_sizes_are_the_documented_ones():
    assert HEADER.size == 40
    assert len(vehicle().encode()) == 128
    assert len(motion(3).encode()) == 40 + 184 + 24
    assert len(actuator(3).encode()) == 40 + 104 + 48


@pytest.mark.parametrize("msg", [vehicle(), motion(3), motion(6), actuator(4)], ids=type)
def test_round_trip(msg):
    out = type(msg).decode(msg.encode())
    assert out == msg
    assert decode_any(msg.encode()) == msg


def test_layout_is_plain_little_endian_structs():
    """What a C decoder would do: fixed offsets, little endian."""
    b = motion(3).encode()
    magic, version, mtype, pid, stream, seq, _stamp = struct.unpack_from("<2sBB16sIQq", b, 0)
    assert (magic, version, mtype, pid.rstrip(b"\0"), stream, seq) == (b"AT", 1, 2, b"atlas1", 0xDEADBEEF, 42)
    src_seq, _src_stamp, t = struct.unpack_from("<Qqd", b, 40)
    assert (src_seq, t) == (41, 3.25)
    n = struct.unpack_from("<H", b, 40 + 180)[0]
    assert n == 3
    assert struct.unpack_from("<3d", b, 40 + 184) == (0.0, 1.5, 3.0)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_garbage_never_decodes_silently(payload):
    try:
        msg = decode_any(payload)
    except DecodeError:
        return
    assert msg.encode() == payload  # it was a valid message after all


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda b: b[:30], "shorter than the 40-byte header"),
        (lambda b: b"XX" + b[2:], "bad magic"),
        (lambda b: b[:2] + bytes([9]) + b[3:], "schema version 9"),
        (lambda b: b[:-8], "must be"),
        (lambda b: b + b"\0" * 8, "must be"),
    ],
)
def test_bad_payloads_name_the_reason(mutate, words):
    with pytest.raises(DecodeError, match=words):
        MotionCommand.decode(mutate(motion().encode()))


def test_non_finite_and_non_unit_values_are_refused():
    v = vehicle()
    v.f_B = (math.nan, 0.0, 0.0)
    with pytest.raises(DecodeError, match="non-finite"):
        VehicleState.decode(v.encode())
    v = vehicle()
    v.q_NB = (2.0, 0.0, 0.0, 0.0)
    with pytest.raises(DecodeError, match="norm"):
        VehicleState.decode(v.encode())
    with pytest.raises(DecodeError, match="type 2, expected 1"):
        VehicleState.decode(motion().encode())


def test_sequence_gate_drops_old_and_duplicates_and_accepts_a_restarted_stream():
    g = SequenceGate()
    h = lambda s, seq: Header("a", s, seq, 0)  # noqa: E731
    assert g.admit(h(1, 0)) and g.admit(h(1, 1))
    assert not g.admit(h(1, 1))  # duplicate
    assert g.admit(h(1, 5)) and g.gaps == 3
    assert not g.admit(h(1, 4))  # out of order
    assert g.admit(h(2, 0))  # a restarted publisher: new stream id
    assert g.dropped_old == 2 and g.new_streams == 2


def test_platform_id_longer_than_its_field_is_refused():
    with pytest.raises(ValueError, match="longer than 16"):
        VehicleState(Header("x" * 17, 0, 0, 0), 0.0, (0, 0, 0), (0, 0, 0)).encode()
