"""Wire messages between stages: a versioned, fixed little-endian binary layout.

Layouts are in ``docs/messages.md`` with byte offsets, so that a C or C++ drive controller
decodes them with one ``struct`` and no dependency on this package. Why a fixed layout and
not zenoh's typed serialization: a drive controller or a PLC gateway should not need a
zenoh serializer to read a command, offsets known at compile time make decoding a copy,
and a length check per message type catches truncation before any field is read.

Every message starts with the same 40-byte header:

    magic "AT" | version u8 | type u8 | platform_id 16 bytes (ASCII, NUL padded)
    | stream_id u32 | seq u64 | stamp_ns i64

``stream_id`` is drawn at random when a publisher starts, so a restarted source is told
from a reordered one; ``seq`` counts from 0 in each stream; ``stamp_ns`` is the sender's
CLOCK_REALTIME in ns when the message was made. Commands also carry the ``seq`` and
``stamp_ns`` of the vehicle state they were computed from, so latency can be traced end
to end. Floats are IEEE 754 float64. Frames and units as in ``atlas_cueing.frames``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

MAGIC = b"AT"
SCHEMA_VERSION = 1
T_VEHICLE_STATE, T_MOTION_COMMAND, T_ACTUATOR_COMMAND = 1, 2, 3
PLATFORM_ID_BYTES = 16

HEADER = struct.Struct("<2sBB16sIQq")
VEHICLE_BODY = struct.Struct("<d3d3d4d")
MOTION_BODY = struct.Struct("<Qqd3d3d3d4d3d3dIHH")
ACTUATOR_BODY = struct.Struct("<Qqd3d3d3dIHH")
MAX_WHEELS = 64

# Command flags
F_STALE_SOURCE = 1  # no vehicle state for source_timeout_ms: washing back to home
F_ESTOP = 2  # emergency stop: braking to rest at the deceleration limits, holding
F_WHEEL_LIMITED = 4  # sphere rate scaled down to keep every wheel within its limits
F_HELD = 8  # the drive side brakes to rest and holds: no valid motion command for
#             stages.command_timeout_ms, or the e-stop is engaged
F_LIMITED = 16  # the drive side limited the gantry command (beyond a limit, or tracking back)


class DecodeError(ValueError):
    """A payload that is not a valid message; the reason is in the text."""


def _pid_bytes(platform_id: str) -> bytes:
    b = platform_id.encode("ascii")
    if len(b) > PLATFORM_ID_BYTES:
        raise ValueError(f"platform id {platform_id!r} is longer than {PLATFORM_ID_BYTES} bytes")
    return b.ljust(PLATFORM_ID_BYTES, b"\0")


@dataclass
class Header:
    platform_id: str
    stream_id: int
    seq: int
    stamp_ns: int


def _pack_header(h: Header, mtype: int) -> bytes:
    return HEADER.pack(MAGIC, SCHEMA_VERSION, mtype, _pid_bytes(h.platform_id), h.stream_id, h.seq, h.stamp_ns)


def _finite(name: str, values) -> None:
    for v in values:
        if not math.isfinite(v):
            raise DecodeError(f"{name}: non-finite value {v}")


def _decode_header(buf: bytes, expect_type: int, min_len: int) -> Header:
    if len(buf) < HEADER.size:
        raise DecodeError(f"payload of {len(buf)} bytes is shorter than the {HEADER.size}-byte header")
    magic, version, mtype, pid, stream_id, seq, stamp = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"schema version {version}, this build reads version {SCHEMA_VERSION}")
    if mtype != expect_type:
        raise DecodeError(f"message type {mtype}, expected {expect_type}")
    if len(buf) < min_len:
        raise DecodeError(f"payload of {len(buf)} bytes is shorter than the {min_len} bytes of its type")
    try:
        platform = pid.rstrip(b"\0").decode("ascii")
    except UnicodeDecodeError:
        raise DecodeError("platform id is not ASCII") from None
    return Header(platform, stream_id, seq, stamp)


def message_type(buf: bytes) -> int:
    """The type byte of a payload (after checking magic and version)."""
    if len(buf) < HEADER.size or buf[:2] != MAGIC:
        raise DecodeError("not an atlas-cueing message")
    if buf[2] != SCHEMA_VERSION:
        raise DecodeError(f"schema version {buf[2]}, this build reads version {SCHEMA_VERSION}")
    return buf[3]


@dataclass
class VehicleState:
    """Vehicle motion at sim time t_s [s]: f_B [m/s^2], w_B [rad/s], q_NB (scalar first)."""

    TYPE: ClassVar[int] = T_VEHICLE_STATE
    SIZE: ClassVar[int] = HEADER.size + VEHICLE_BODY.size
    FIELDS: ClassVar[tuple[str, ...]] = ("t_s", "fx", "fy", "fz", "p", "q", "r", "qw", "qx", "qy", "qz")

    header: Header
    t_s: float
    f_B: tuple[float, float, float]
    w_B: tuple[float, float, float]
    q_NB: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def encode(self) -> bytes:
        return _pack_header(self.header, self.TYPE) + VEHICLE_BODY.pack(self.t_s, *self.f_B, *self.w_B, *self.q_NB)

    @classmethod
    def decode(cls, buf: bytes) -> VehicleState:
        h = _decode_header(buf, cls.TYPE, cls.SIZE)
        if len(buf) != cls.SIZE:
            raise DecodeError(f"vehicle state is {cls.SIZE} bytes, got {len(buf)}")
        v = VEHICLE_BODY.unpack_from(buf, HEADER.size)
        _finite("vehicle state", v)
        qn = math.sqrt(sum(x * x for x in v[7:11]))
        if abs(qn - 1.0) > 1e-3:
            raise DecodeError(f"vehicle state: attitude quaternion has norm {qn:.6g}, not 1")
        return cls(h, v[0], v[1:4], v[4:7], tuple(x / qn for x in v[7:11]))  # type: ignore[arg-type]

    def fields(self) -> list[str]:
        return list(self.FIELDS)

    def row(self) -> list[float]:
        return [self.t_s, *self.f_B, *self.w_B, *self.q_NB]


@dataclass
class MotionCommand:
    """What cueing asks of the platform at control time t_s [s].

    p, v, a: gantry position [m], velocity [m/s], acceleration [m/s^2] in W; q_WC: cockpit
    attitude; Omega, Omega_dot: sphere rate [rad/s] and angular acceleration [rad/s^2] in
    W; wheels: exact inverse-kinematics wheel speeds [rad/s].
    """

    TYPE: ClassVar[int] = T_MOTION_COMMAND

    header: Header
    source_seq: int
    source_stamp_ns: int
    t_s: float
    p: tuple
    v: tuple
    a: tuple
    q_WC: tuple
    Omega: tuple
    Omega_dot: tuple
    flags: int = 0
    wheels: tuple = field(default_factory=tuple)

    @staticmethod
    def size(n: int) -> int:
        return HEADER.size + MOTION_BODY.size + 8 * n

    def encode(self) -> bytes:
        n = len(self.wheels)
        return (_pack_header(self.header, self.TYPE)
                + MOTION_BODY.pack(self.source_seq, self.source_stamp_ns, self.t_s, *self.p, *self.v, *self.a,
                                   *self.q_WC, *self.Omega, *self.Omega_dot, self.flags, n, 0)
                + struct.pack(f"<{n}d", *self.wheels))

    @classmethod
    def decode(cls, buf: bytes) -> MotionCommand:
        h = _decode_header(buf, cls.TYPE, cls.size(0))
        b = MOTION_BODY.unpack_from(buf, HEADER.size)
        n = b[23]
        if n > MAX_WHEELS or len(buf) != cls.size(n):
            raise DecodeError(f"motion command with {n} wheels must be {cls.size(n)} bytes, got {len(buf)}")
        wheels = struct.unpack_from(f"<{n}d", buf, HEADER.size + MOTION_BODY.size)
        _finite("motion command", b[2:23] + wheels)
        return cls(h, b[0], b[1], b[2], b[3:6], b[6:9], b[9:12], b[12:16], b[16:19], b[19:22], b[22], wheels)

    @classmethod
    def from_row(cls, header: Header, source_seq: int, source_stamp_ns: int, t_s: float, row: np.ndarray,
                 flags: int = 0) -> MotionCommand:
        """From an engine command row (layout ``washout.COMMAND_FIELDS`` then wheels)."""
        r = row.tolist()
        return cls(header, source_seq, source_stamp_ns, t_s, tuple(r[0:3]), tuple(r[3:6]), tuple(r[6:9]),
                   tuple(r[9:13]), tuple(r[13:16]), tuple(r[16:19]), flags, tuple(r[19:]))

    def fields(self) -> list[str]:
        return ["t_s", "source_seq", "flags", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "qw", "qx", "qy",
                "qz", "wx", "wy", "wz", "dwx", "dwy", "dwz", *[f"w{k + 1}" for k in range(len(self.wheels))]]

    def row(self) -> list[float]:
        return [self.t_s, self.source_seq, self.flags, *self.p, *self.v, *self.a, *self.q_WC, *self.Omega,
                *self.Omega_dot, *self.wheels]


@dataclass
class ActuatorCommand:
    """What the drives get at control time t_s [s].

    Gantry axis position [m], velocity [m/s], acceleration [m/s^2] per axis x, y, z; wheel
    speeds [rad/s] and wheel accelerations [rad/s^2] per wheel.
    """

    TYPE: ClassVar[int] = T_ACTUATOR_COMMAND

    header: Header
    source_seq: int
    source_stamp_ns: int
    t_s: float
    axis_pos: tuple
    axis_vel: tuple
    axis_acc: tuple
    flags: int = 0
    wheel_speed: tuple = field(default_factory=tuple)
    wheel_accel: tuple = field(default_factory=tuple)

    @staticmethod
    def size(n: int) -> int:
        return HEADER.size + ACTUATOR_BODY.size + 16 * n

    def encode(self) -> bytes:
        n = len(self.wheel_speed)
        if len(self.wheel_accel) != n:
            raise ValueError("wheel_speed and wheel_accel differ in length")
        return (_pack_header(self.header, self.TYPE)
                + ACTUATOR_BODY.pack(self.source_seq, self.source_stamp_ns, self.t_s, *self.axis_pos,
                                     *self.axis_vel, *self.axis_acc, self.flags, n, 0)
                + struct.pack(f"<{2 * n}d", *self.wheel_speed, *self.wheel_accel))

    @classmethod
    def decode(cls, buf: bytes) -> ActuatorCommand:
        h = _decode_header(buf, cls.TYPE, cls.size(0))
        b = ACTUATOR_BODY.unpack_from(buf, HEADER.size)
        n = b[13]
        if n > MAX_WHEELS or len(buf) != cls.size(n):
            raise DecodeError(f"actuator command with {n} wheels must be {cls.size(n)} bytes, got {len(buf)}")
        w = struct.unpack_from(f"<{2 * n}d", buf, HEADER.size + ACTUATOR_BODY.size)
        _finite("actuator command", b[2:12] + w)
        return cls(h, b[0], b[1], b[2], b[3:6], b[6:9], b[9:12], b[12], w[:n], w[n:])

    def fields(self) -> list[str]:
        n = len(self.wheel_speed)
        return ["t_s", "source_seq", "flags", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az",
                *[f"w{k + 1}" for k in range(n)], *[f"dw{k + 1}" for k in range(n)]]

    def row(self) -> list[float]:
        return [self.t_s, self.source_seq, self.flags, *self.axis_pos, *self.axis_vel, *self.axis_acc,
                *self.wheel_speed, *self.wheel_accel]


Message = VehicleState | MotionCommand | ActuatorCommand
DECODERS: dict[int, Callable[[bytes], Message]] = {
    T_VEHICLE_STATE: VehicleState.decode,
    T_MOTION_COMMAND: MotionCommand.decode,
    T_ACTUATOR_COMMAND: ActuatorCommand.decode,
}


def decode_any(buf: bytes) -> Message:
    t = message_type(buf)
    if t not in DECODERS:
        raise DecodeError(f"unknown message type {t}")
    return DECODERS[t](buf)


class SequenceGate:
    """Drops out-of-order and duplicate messages of a stream; counts what it saw.

    A new ``stream_id`` (a restarted publisher) starts a new sequence.
    """

    def __init__(self) -> None:
        self.stream_id: int | None = None
        self.last_seq = -1
        self.dropped_old = 0
        self.gaps = 0
        self.new_streams = 0

    def admit(self, h: Header) -> bool:
        if h.stream_id != self.stream_id:
            self.stream_id = h.stream_id
            self.last_seq = h.seq
            self.new_streams += 1
            return True
        if h.seq <= self.last_seq:
            self.dropped_old += 1
            return False
        if h.seq > self.last_seq + 1:
            self.gaps += h.seq - self.last_seq - 1
        self.last_seq = h.seq
        return True
