"""What the operator console is sent: one telemetry frame from the latest messages of the
three streams, at most ``max_hz`` a second, into a bounded queue per browser that drops
the oldest frame (and counts it) rather than wait for a slow reader.

Pure: no I/O framework. The api stage (``atlas_cueing_services.console``) feeds it the raw
payloads it hears on zenoh and serves the frames as server-sent events. Messages are
decoded only through :mod:`atlas_cueing.messages`.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from .frames import G_W, rotation_matrix
from .messages import F_LIMITED, FLAGS, ActuatorCommand, DecodeError, MotionCommand, VehicleState, decode_any

#: Names of the command flag bits: the table of docs/messages.md, and LIMITED (the gantry)
#: where that table does not have it yet.
FLAG_NAMES: tuple[tuple[int, str], ...] = tuple((bit, name) for bit, name, _ in FLAGS) + (
    () if any(bit == F_LIMITED for bit, _, _ in FLAGS) else ((F_LIMITED, "LIMITED"),))


def flag_names(flags: int) -> list[str]:
    """The names of the bits set in a command's flags (unknown bits as ``BIT<n>``)."""
    out = [name for bit, name in FLAG_NAMES if flags & bit]
    known = sum(bit for bit, _ in FLAG_NAMES)
    rest = flags & ~known
    out += [f"BIT{k}" for k in range(32) if rest & (1 << k)]
    return out


class DropOldestQueue:
    """A bounded FIFO: when full, ``put`` drops the oldest item and counts it.

    Used from one thread (the api's event loop): a slow reader loses old frames, never
    makes the writer wait."""

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"a queue needs room for at least 1 item, got maxlen={maxlen}")
        self.items: collections.deque[Any] = collections.deque()
        self.maxlen = maxlen
        self.dropped = 0
        self.put_count = 0

    def put(self, item: Any) -> bool:
        """Append ``item``; True when an older one had to be dropped for it."""
        self.put_count += 1
        dropped = len(self.items) >= self.maxlen
        if dropped:
            self.items.popleft()
            self.dropped += 1
        self.items.append(item)
        return dropped

    def get(self) -> Any:
        """The oldest item (IndexError when empty)."""
        return self.items.popleft()

    def __len__(self) -> int:
        return len(self.items)


class RateLimiter:
    """At most ``max_hz`` events a second: ``due(now)`` says whether one may happen at
    monotonic time ``now`` [s] (and, if so, takes it)."""

    def __init__(self, max_hz: float) -> None:
        if not (math.isfinite(max_hz) and max_hz > 0):
            raise ValueError(f"max_hz must be a positive number, got {max_hz!r}")
        self.period = 1.0 / max_hz
        self.last: float | None = None
        self.count = 0

    def due(self, now: float) -> bool:
        if self.last is not None and now - self.last < self.period:
            return False
        self.last = now
        self.count += 1
        return True


def _r(v: Iterable[float], nd: int = 5) -> list[float]:
    return [round(float(x), nd) for x in v]


class LatestMessages:
    """The newest payload of each stream (raw bytes, decoded only when a frame is made:
    at 60 Hz, not at the 1 kHz the streams run at). Counts what arrived."""

    STREAMS = ("vehicle", "motion", "actuator")

    def __init__(self) -> None:
        self.payloads: dict[str, bytes] = {}
        self.received_ns: dict[str, int] = {}  # when each newest payload arrived (CLOCK_REALTIME)
        self.received: collections.Counter[str] = collections.Counter()
        self.generation = 0  # bumps on every payload: a frame is made only when it moved
        self.bad: collections.Counter[str] = collections.Counter()
        self.last_error = ""

    def put(self, stream: str, payload: bytes, received_ns: int) -> None:
        self.payloads[stream] = payload
        self.received_ns[stream] = received_ns
        self.received[stream] += 1
        self.generation += 1

    def decoded(self) -> dict[str, Any]:
        """The newest message of each stream that decodes as its type (a bad payload is
        counted and left out: the console shows what it can)."""
        want = {"vehicle": VehicleState, "motion": MotionCommand, "actuator": ActuatorCommand}
        out: dict[str, Any] = {}
        for stream, payload in list(self.payloads.items()):
            try:
                msg = decode_any(payload)
                if not isinstance(msg, want[stream]):
                    raise DecodeError(f"a {type(msg).__name__} on the {stream} stream")
            except DecodeError as err:
                self.bad[stream] += 1
                self.last_error = f"{stream}: {err}"
                del self.payloads[stream]
                continue
            out[stream] = msg
        return out


def telemetry_frame(vehicle: VehicleState | None, motion: MotionCommand | None, actuator: ActuatorCommand | None,
                    now_ns: int, actuator_received_ns: int | None = None) -> dict[str, Any]:
    """One frame for the console (JSON-ready, SI units).

    ``vehicle``: f [m/s^2] and w [rad/s] in body axes, q_NB. ``cockpit``: what the platform
    gives the rider in cockpit axes, f_C = R_CW (a_W - g_W) and w_C = R_CW Omega, and q_WC.
    ``gantry``: axis positions [m] and velocities [m/s] the drives were sent. ``wheels``:
    their speeds [rad/s]. ``flags``: the actuator command's (else the motion command's).
    ``latency_ms``: when the actuator command arrived (``actuator_received_ns``, else now)
    minus the stamp of the vehicle state it came from: end to end, vehicle to drives (both
    clocks CLOCK_REALTIME on one machine)."""
    frame: dict[str, Any] = {"now_ns": now_ns}
    if vehicle is not None:
        frame["vehicle"] = {"t_s": vehicle.t_s, "seq": vehicle.header.seq, "f": _r(vehicle.f_B),
                            "w": _r(vehicle.w_B), "q": _r(vehicle.q_NB, 6)}
    q = np.asarray(motion.q_WC, dtype=float) if motion is not None else None
    if q is not None and not np.linalg.norm(q) > 1e-6:
        frame["errors"] = ["motion command: attitude quaternion of norm 0 (the cockpit is not shown)"]
        motion = None
    if motion is not None:
        assert q is not None
        R = rotation_matrix(q / np.linalg.norm(q))
        f_C = R.T @ (np.asarray(motion.a, dtype=float) - G_W)
        w_C = R.T @ np.asarray(motion.Omega, dtype=float)
        frame["cockpit"] = {"t_s": motion.t_s, "f": _r(f_C), "w": _r(w_C), "q": _r(motion.q_WC, 6),
                            "p": _r(motion.p), "flags": motion.flags}
    if actuator is not None:
        frame["gantry"] = {"p": _r(actuator.axis_pos), "v": _r(actuator.axis_vel)}
        frame["wheels"] = _r(actuator.wheel_speed, 4)
        arrived = now_ns if actuator_received_ns is None else actuator_received_ns
        frame["latency_ms"] = round((arrived - actuator.source_stamp_ns) / 1e6, 3)
        frame["t_s"] = actuator.t_s
    flags = actuator.flags if actuator is not None else motion.flags if motion is not None else 0
    frame["flags"] = flags
    frame["flag_names"] = flag_names(flags)
    return frame
