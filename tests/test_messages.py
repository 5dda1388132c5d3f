"""The wire format: round trips, and every kind of bad payload refused with a reason."""

from __future__ import annotations

import dataclasses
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
DIGESTS_V2 = ["f7b1542eaf7ded66", "1aa5970f4d06890d", "3da04fe138a416dd"]  # vehicle, actuator: the v1 bytes
finite = st.floats(-1e6, 1e6, allow_nan=False)


def vehicle() -> VehicleState:
    return VehicleState(H, 12.5, (0.1, -0.2, -9.80665), (0.01, 0.02, 0.03), (1.0, 0.0, 0.0, 0.0))


def motion(n: int = 3) -> MotionCommand:
    return MotionCommand(H, 41, 1_700_000_000_000_000_000, 3.25, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6), (0.7, 0.8, 0.9),
                         (1.0, 0.0, 0.0, 0.0), (0.01, 0.02, 0.03), (0.1, 0.2, 0.3), 5, horizon_t0_s=3.25,
                         horizon_step_s=0.005, horizon=tuple(0.01 * k for k in range(120)),
                         wheels=tuple(np.arange(n) * 1.5))


def actuator(n: int = 3) -> ActuatorCommand:
    return ActuatorCommand(H, 41, 7, 3.25, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6), (0.7, 0.8, 0.9), 0,
                           tuple(np.arange(n) * 1.0), tuple(np.arange(n) * -2.0))


def test_sizes_are_the_documented_ones():
    assert HEADER.size == 40
    assert len(vehicle().encode()) == 128
    assert len(motion(3).encode()) == 40 + 184 + 16 + 8 * 120 + 24  # v2: horizon t0, step, 8 x 15 floats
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
    assert (magic, version, mtype, pid.rstrip(b"\0"), stream, seq) == (b"AT", 2, 2, b"atlas1", 0xDEADBEEF, 42)
    src_seq, _src_stamp, t = struct.unpack_from("<Qqd", b, 40)
    assert (src_seq, t) == (41, 3.25)
    n = struct.unpack_from("<H", b, 40 + 180)[0]
    assert n == 3
    assert struct.unpack_from("<2d", b, 40 + 184) == (3.25, 0.005)  # horizon t0, step
    assert struct.unpack_from("<3d", b, 40 + 184 + 16 + 960) == (0.0, 1.5, 3.0)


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


def _golden(version: int) -> tuple[bytes, bytes, bytes]:
    """The wire bytes of :func:`vehicle`, :func:`motion` (3) and :func:`actuator` (2), packed
    by hand with the formats of a schema version (independent of the tables)."""
    head = struct.pack("<2sBB16sIQq", b"AT", 1, 0, b"atlas1".ljust(16, b"\0"), 0xDEADBEEF, 42,
                       1_700_000_000_123_456_789)
    # the version byte is the message type's: the motion command's went to 2 with the horizon
    typed = lambda t: head[:2] + bytes([version if t == 2 else 1, t]) + head[4:]  # noqa: E731
    v = typed(1) + struct.pack("<d3d3d4d", 12.5, 0.1, -0.2, -9.80665, 0.01, 0.02, 0.03, 1.0, 0.0, 0.0, 0.0)
    horizon = struct.pack("<2d120d", 3.25, 0.005, *(0.01 * k for k in range(120))) if version >= 2 else b""
    m = typed(2) + struct.pack("<Qqd3d3d3d4d3d3dIHH", 41, 1_700_000_000_000_000_000, 3.25, 0.1, 0.2, 0.3,
                               0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03, 0.1, 0.2, 0.3,
                               5, 3, 0) + horizon + struct.pack("<3d", 0.0, 1.5, 3.0)
    a = typed(3) + struct.pack("<Qqd3d3d3dIHH4d", 41, 7, 3.25, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9,
                               0, 2, 0, 0.0, 1.0, -0.0, -2.0)
    return v, m, a


def test_golden_bytes_of_schema_version_2():
    """The wire bytes as packed by hand, pinned by hash: a change of the tables that moves
    a byte fails here."""
    import hashlib

    v, m, a = _golden(2)
    assert vehicle().encode() == v
    assert motion(3).encode() == m
    assert actuator(2).encode() == a
    digests = [hashlib.sha256(b).hexdigest()[:16] for b in (v, m, a)]
    assert digests == DIGESTS_V2


def test_version_1_messages_are_still_read():
    """A version-1 producer (an older source or a third-party drive gateway) is understood:
    the same messages, and a motion command without a horizon."""
    v, m, a = _golden(1)
    assert VehicleState.decode(v) == vehicle()
    assert ActuatorCommand.decode(a) == actuator(2)
    old = MotionCommand.decode(m)
    assert old.horizon_step_s == 0.0 and old.horizon_nodes() is None
    assert dataclasses.replace(old, horizon_t0_s=3.25, horizon_step_s=0.005,
                               horizon=tuple(0.01 * k for k in range(120))) == motion(3)
    with pytest.raises(DecodeError, match="schema version 3"):
        MotionCommand.decode(m[:2] + bytes([3]) + m[3:])
    with pytest.raises(DecodeError, match="schema version 2 of message type 3"):
        ActuatorCommand.decode(a[:2] + bytes([2]) + a[3:])  # an actuator command is still version 1


def test_a_horizon_reads_as_timed_setpoints():
    nodes = motion(3).horizon_nodes()
    assert nodes.shape == (8, 16)
    np.testing.assert_allclose(nodes[:, 0], 3.25 + 0.005 * np.arange(1, 9))
    np.testing.assert_allclose(nodes[1, 1:], 0.01 * np.arange(15, 30))
    bad = dataclasses.replace(motion(3), horizon_step_s=-0.001).encode()
    with pytest.raises(DecodeError, match="horizon step"):
        MotionCommand.decode(bad)


def test_csv_columns_and_rows_come_from_the_tables():
    assert VehicleState.FIELDS == ("t_s", "fx", "fy", "fz", "p", "q", "r", "qw", "qx", "qy", "qz")
    m = motion(2)
    assert m.fields() == ["t_s", "source_seq", "flags", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az",
                          "qw", "qx", "qy", "qz", "wx", "wy", "wz", "dwx", "dwy", "dwz", "w1", "w2"]
    assert len(m.row()) == len(m.fields()) and m.row()[:3] == [3.25, 41, 5]
    a = actuator(2)
    assert a.fields()[-4:] == ["w1", "w2", "dw1", "dw2"] and len(a.row()) == len(a.fields())
    assert vehicle().row() == [12.5, 0.1, -0.2, -9.80665, 0.01, 0.02, 0.03, 1.0, 0.0, 0.0, 0.0]


def test_motion_command_row_is_the_washout_command_row():
    from atlas_cueing import washout
    from atlas_cueing.messages import COMMAND_ROW, command_row

    assert washout.COMMAND_FIELDS == tuple(COMMAND_ROW.columns(0))
    assert (washout.C_P, washout.C_V, washout.C_A, washout.C_Q, washout.C_OM, washout.C_OMD, washout.C_WHEELS) == \
        (0, 3, 6, 9, 13, 16, 19)
    row = np.arange(washout.C_WHEELS + 3, dtype=float)
    m = MotionCommand.from_row(H, 1, 2, 0.5, row, 4)
    assert m.p == (0.0, 1.0, 2.0) and m.q_WC == (9.0, 10.0, 11.0, 12.0) and m.wheels == (19.0, 20.0, 21.0)
    assert m.Omega_dot == tuple(row[washout.C_OMD:washout.C_OMD + 3])
    back = command_row(p=m.p, v=m.v, a=m.a, q_WC=m.q_WC, Omega=m.Omega, Omega_dot=m.Omega_dot, wheels=m.wheels)
    np.testing.assert_array_equal(back, row)
    np.testing.assert_array_equal(m.to_row(), row)


def test_docs_offset_tables_are_the_tables():
    """docs/messages.md holds the generated tables; regenerate with
    ``python -m atlas_cueing.messages --doc --write docs/messages.md``."""
    from pathlib import Path

    from atlas_cueing.messages import doc_section, markdown_tables

    doc = (Path(__file__).resolve().parents[1] / "docs" / "messages.md").read_text()
    assert doc_section(doc) == markdown_tables()


def test_offsets_of_the_tables_are_the_v1_offsets():
    """Version 2 only appended the horizon: every version-1 offset is where it was."""
    from atlas_cueing.messages import ACTUATOR_TABLE, MOTION_TABLE, MOTION_TABLE_V1

    for t in (MOTION_TABLE, MOTION_TABLE_V1):
        assert t.byte_offset("flags") == 176 and t.byte_offset("n") == 180
    assert MOTION_TABLE_V1.nbytes == 184 and ACTUATOR_TABLE.nbytes == 104
    assert MOTION_TABLE.byte_offset("horizon_t0_s") == 184 and MOTION_TABLE.nbytes == 184 + 16 + 960
    assert ACTUATOR_TABLE.byte_offset("axis_acc") == 72
