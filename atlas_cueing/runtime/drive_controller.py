"""The drive side's decisions: the last line between cueing and the machine.

:class:`DriveController` turns motion commands into actuator commands and enforces the
limits of ``gantry.limits`` and ``drives`` on every one of them, whatever arrives:

* gantry, per axis of W: position, velocity, acceleration and jerk, with the braking
  curve inside the stroke (``workspace.follow_axis``): a command that is reachable within
  the limits passes through exactly, anything else is tracked within them;
* sphere, as a vector in W: angular velocity |Omega|, acceleration |Omega_dot| and jerk,
  and every wheel's speed and acceleration (omega = G Omega), the direction of a change
  kept (wheels are never limited one by one, which would make them fight);
* a limit made tighter while moving is reached by braking within the jerk limit, never by
  a step: the limit in force moves from the old value to the new one as the motion allows
  (position: as the axis comes inside; velocity at half the deceleration limit;
  acceleration at half the jerk limit).

It takes commands from one producer at a time (``StreamFollower``) and flags what it
limited. When the next command is late (half a period past its time) it rides through:
it plays out the last command's horizon (cueing's prediction of its next ticks), a tick
each period through the same limits, flagged RIDE_THROUGH, for up to
``stages.ride_through_ms``; commands that arrive for times already played out refresh the
plan and are not played again, the first one ahead of it is followed (within the jerk
limit: no step). After ``stages.command_timeout_ms`` without a followed command (the
watchdog, as without a horizon; the ride-through is at most that long), and at once under
e-stop, it brakes to rest and holds until a command is followed again. Time comes in as
``now`` [s] (monotonic), the header stamp as ``wall_ns``; there is no clock, thread or
socket here.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from ..config import PlatformConfig
from ..envelope import MachineEnvelope, process_envelope
from ..kinematics import geometry_from_config
from ..messages import (
    F_ESTOP,
    F_HELD,
    F_LIMITED,
    F_RIDE_THROUGH,
    F_WHEEL_LIMITED,
    HORIZON_NODE,
    HORIZON_NODES,
    ActuatorCommand,
    DecodeError,
    Header,
    MotionCommand,
)
from .drive_tick import SETPOINT_SIZE, drive_tick, ease_into_limits, warm_up
from .streams import StreamFollower

#: A command field beyond this (SI units) is a fault, refused before any arithmetic.
MAX_MAGNITUDE = 1e4

#: Commands a second the drive side admits from its producer, as a multiple of the control
#: rate (a flood beyond it is refused and counted).
FLOOD_FACTOR = 1.5

#: A command this late (in periods past the previous one) is ridden through. Cueing's ticks
#: may come two periods apart (one runs early when input arrives) and scheduling jitter
#: of a few periods is ordinary: the drives wait through that (a command they then get is
#: followed exactly), and ride through what is longer (a stall).
LATE_PERIODS = 5.0
#: A late command during a ride: the next ride tick waits this long for the command after
#: it (a stream come back on a later latency is met again within a tick or two).
REANCHOR_PERIODS = 1.5

#: A command for a control time the drives have already ridden through is late (not
#: followed: time would step back, and a backlog would be replayed at once); a ride gets at
#: most ``ride_through_ms`` ahead, so a command further behind than that (and these periods
#: of slack) is a new time base and is followed, as is any command when the drives have
#: not ridden since the last one they followed (or hold).
#: The ride stops at ``ride_through_ms``, so the stream always gets ahead again.
LATE_SLACK_PERIODS = 3

#: A ride-through this long (in ticks) or longer is logged (shorter ones are counted).
LOG_RIDE_TICKS = 5


@dataclass
class DriveState:
    """Where the drives are: gantry p [m], v [m/s], a [m/s^2] in W; q_WC (scalar first);
    sphere Omega [rad/s] and Omega_dot [rad/s^2] in W."""

    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    Omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    Omega_dot: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        # own, contiguous float64 copies: the compiled drive tick moves them in place
        for name in ("p", "v", "a", "q", "Omega", "Omega_dot"):
            setattr(self, name, np.array(getattr(self, name), dtype=np.float64))

    def at_rest(self, tol: float = 1e-9) -> bool:
        return bool(max(np.abs(self.v).max(), np.abs(self.a).max(), np.abs(self.Omega).max(),
                        np.abs(self.Omega_dot).max()) < tol)

    def as_dict(self) -> dict:
        return {"p": self.p.tolist(), "v": self.v.tolist(), "a": self.a.tolist(), "q_WC": self.q.tolist(),
                "Omega": self.Omega.tolist(), "Omega_dot": self.Omega_dot.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> DriveState:
        """From :meth:`as_dict`; every value checked finite and of the right shape."""
        def vec(name: str, n: int, default: list[float]) -> np.ndarray:
            x = np.asarray(d.get(name, default), dtype=float)
            if x.shape != (n,) or not np.all(np.isfinite(x)):
                raise ValueError(f"drive state {name}: expected {n} finite numbers")
            return x

        q = vec("q_WC", 4, [1.0, 0.0, 0.0, 0.0])
        nq = float(np.linalg.norm(q))
        if abs(nq - 1.0) > 1e-3:
            raise ValueError("drive state q_WC: not a unit quaternion")
        return cls(vec("p", 3, [0.0] * 3), vec("v", 3, [0.0] * 3), vec("a", 3, [0.0] * 3), q / nq,
                   vec("Omega", 3, [0.0] * 3), vec("Omega_dot", 3, [0.0] * 3))


class DriveLimits:
    """The limits of one config as arrays, each no more than the machine envelope allows
    (a config is checked against it when it is accepted; the drive side does not rely on
    that); ``G`` the exact inverse kinematics."""

    def __init__(self, cfg: PlatformConfig, envelope: MachineEnvelope | None = None) -> None:
        env = envelope or process_envelope()
        lim, d, eg = cfg.gantry.limits, cfg.drives, env.gantry
        self.P = np.minimum(np.array(lim.position_m, float), eg.position_m.max)
        self.V = np.minimum(np.array(lim.velocity_m_s, float), eg.velocity_m_s.max)
        self.A = np.minimum(np.array(lim.acceleration_m_s2, float), eg.acceleration_m_s2.max)
        self.J = np.minimum(np.array(lim.jerk_m_s3, float), eg.jerk_m_s3.max)
        wn = cfg.gantry.track_wn_rad_s
        self.kp, self.kv = wn * wn, 2.0 * wn
        self.dt = 1.0 / cfg.rates.control_hz
        self.G = np.ascontiguousarray(geometry_from_config(cfg.geometry).G)
        self.wheel_speed = min(d.max_wheel_speed_rad_s, env.wheel.speed_rad_s.max)
        self.wheel_accel = min(d.max_wheel_accel_rad_s2, env.wheel.accel_rad_s2.max)
        self.sphere_rate = min(d.max_sphere_rate_rad_s, env.sphere.rate_rad_s.max)
        self.sphere_accel = min(d.max_sphere_accel_rad_s2, env.sphere.accel_rad_s2.max)
        self.sphere_jerk = min(d.max_sphere_jerk_rad_s3, env.sphere.jerk_rad_s3.max)
        #: the sphere's limits in ``drive_tick.SPHERE_LIMITS`` order
        self.s_lim = np.array([self.sphere_rate, self.sphere_accel, self.sphere_jerk, self.wheel_speed,
                               self.wheel_accel])


#: Values in a command's horizon: its nodes of (p, v, a, Omega, Omega_dot).
HORIZON_SIZE = HORIZON_NODES * HORIZON_NODE.size


def _beyond(values: tuple) -> bool:
    """Some value not finite or of magnitude above MAX_MAGNITUDE (``values`` not empty).
    ``max``/``min`` miss a NaN after the first element (every comparison with it is false):
    the sum carries it."""
    return not (max(values) <= MAX_MAGNITUDE and min(values) >= -MAX_MAGNITUDE) or math.isnan(sum(values))


def _horizon_end(cmd: MotionCommand) -> float:
    """Control time of the last node of a command's horizon [s] (as ``horizon_nodes``)."""
    return cmd.horizon_t0_s + cmd.horizon_step_s * HORIZON_NODES


class DriveController:
    """Motion commands in, actuator commands out, within the limits (module doc)."""

    def __init__(self, cfg: PlatformConfig, stream_id: int, state: DriveState | None = None) -> None:
        self.cfg = cfg
        self.pid = cfg.platform_id
        self.lim = DriveLimits(cfg)
        self.dt = self.lim.dt
        self.stream_id = stream_id
        self.seq = 0
        self.s = state or DriveState()
        self.restored = state is not None  # where the drives were when this process started
        # limits in force: the config's, or on the way to them after a tighter config
        L = self.lim
        self.P_eff, self.V_eff, self.A_eff, self.J_eff = L.P.copy(), L.V.copy(), L.A.copy(), L.J.copy()
        self.s_eff = L.s_lim.copy()  # the sphere's, in drive_tick.SPHERE_LIMITS order
        self._c = np.zeros(SETPOINT_SIZE)  # the setpoint of a tick (p, v, a, Omega, Omega_dot)
        self._ease_into_limits()
        warm_up(self.lim)  # nothing compiles (seconds, on a cold cache) at the first command
        self.follower = StreamFollower(takeover_s=cfg.stages.command_timeout_ms * 1e-3,
                                       rate_hz=FLOOD_FACTOR * cfg.rates.control_hz, burst=50.0)
        self.t_s = 0.0
        self.last_cmd: float | None = None  # when the last valid command was followed
        self.commands_seen = 0
        self.holding = False
        self.hold_since: float | None = None
        self.hold_event = False  # this hold braked from motion, or is an e-stop (logged)
        self.estop = False
        self.counters: collections.Counter[str] = collections.Counter()
        self.events: list[str] = []  # what the adapter should log, once each (drained by it)
        self.latency_us: list[float] = []  # e2e of the first command from each vehicle state
        self._latency_seq = -1
        self._next_hold = 0.0
        # the plan a late command is ridden through on: the last followed command's setpoint
        # then its horizon, rows (t [s], p, v, a, Omega, Omega_dot); rows 0 .. plan_n - 1 used
        self.plan = np.zeros((HORIZON_NODES + 1, 16))
        self.plan_n = 0
        self._plan_meta = (0, 0, 0)  # (flags, source seq, source stamp) of the plan's command
        # the plan is made from its command only when a tick rides on it (most never do):
        # until then the command waits here, and the time of the plan's last row is known
        self._plan_cmd: MotionCommand | None = None
        self._plan_end = -math.inf
        self.played_until: float | None = None  # control time played out of the plan
        self.ride_since: float | None = None
        self.ride_ticks = 0
        self._next_ride = math.inf
        self._followed_stream: int | None = None
        self._t_followed = 0.0  # control time of the last followed command

    # -- configuration and e-stop ------------------------------------------------------------

    def apply(self, cfg: PlatformConfig) -> None:
        """New limits from the next command on; a tighter one is reached by braking."""
        if cfg.rates.control_hz != self.cfg.rates.control_hz:
            raise ValueError("rates.control_hz changes only with a restart")
        self.cfg, self.lim = cfg, DriveLimits(cfg)
        self.follower.takeover_s = cfg.stages.command_timeout_ms * 1e-3
        self._ease_into_limits()

    def on_estop(self, on: bool) -> None:
        if on and not self.estop:
            self.counters["estops"] += 1
        self.estop = on

    # -- the limits in force ------------------------------------------------------------------

    def _ease_into_limits(self) -> None:
        """Move the limits in force towards the config's as far as the motion allows.

        A looser limit takes effect at once. A tighter one is reached by braking: the
        acceleration and jerk limits in force stay the old ones until the motion is inside
        the new limits (so braking keeps the capacity the motion was planned with); the
        velocity limit comes down at half the deceleration limit; the stroke in force never
        ends inside the point where the present motion can stop (it comes in as the axis
        does, tracking a command clipped to the new stroke). The sphere's speed limit in
        force never falls below where the sphere still goes while its outward acceleration
        is taken to zero within the jerk limit (a limit met while accelerating is no step).
        (Computed by ``drive_tick.ease_into_limits``; every drive tick does this first.)
        """
        s, L = self.s, self.lim
        ease_into_limits(s.p, s.v, s.a, s.Omega, s.Omega_dot, L.P, L.V, L.A, L.J, self.P_eff, self.V_eff,
                         self.A_eff, self.J_eff, L.s_lim, self.s_eff, L.G, self.dt)

    # -- one drive tick -----------------------------------------------------------------------

    def _step(self, c: np.ndarray) -> tuple[bool, bool]:
        """One tick of the drives towards the setpoint c (p, v, a, Omega, Omega_dot in W:
        ``drive_tick.SETPOINT_SIZE``), within the limits in force: gantry per axis through
        ``workspace.follow_axis`` (a reachable command passes through exactly), the sphere
        as a vector (jerk, acceleration, wheel acceleration, then its speed on a braking
        curve; the direction of a change kept). Returns (gantry limited, sphere limited)."""
        s, L = self.s, self.lim
        # the compiled tick trusts its arrays (no bounds checks): 15 contiguous float64 values
        if c.shape != (SETPOINT_SIZE,) or c.dtype != np.float64 or not c.flags.c_contiguous:
            raise ValueError(f"a drive setpoint is {SETPOINT_SIZE} contiguous float64 values, got {c.shape} {c.dtype}")
        lim_g, lim_s, clamps, clamped = drive_tick(
            s.p, s.v, s.a, s.q, s.Omega, s.Omega_dot, c, L.P, L.V, L.A, L.J, self.P_eff, self.V_eff, self.A_eff,
            self.J_eff, L.s_lim, self.s_eff, L.G, L.kp, L.kv, self.dt)
        if clamps:
            self.counters["position_clamps"] += clamps
        if clamped:
            self.counters["sphere_speed_clamps"] += 1
        return lim_g, lim_s

    def _actuator(self, flags: int, src_seq: int, src_stamp: int, wall_ns: int) -> ActuatorCommand:
        s, G = self.s, self.lim.G
        h = Header(self.pid, self.stream_id, self.seq, wall_ns)
        self.seq += 1
        return ActuatorCommand(h, src_seq, src_stamp, self.t_s, tuple(s.p.tolist()), tuple(s.v.tolist()),
                               tuple(s.a.tolist()), flags, tuple((G @ s.Omega).tolist()),
                               tuple((G @ s.Omega_dot).tolist()))

    # -- inputs --------------------------------------------------------------------------------

    def invalid(self, cmd: MotionCommand) -> str | None:
        """Why a motion command cannot be followed at all, or None (limits are not a reason:
        a command beyond them is followed within them)."""
        if cmd.header.platform_id != self.pid:
            return f"motion command of platform {cmd.header.platform_id!r}"
        if len(cmd.wheels) != self.lim.G.shape[0]:
            return f"{len(cmd.wheels)} wheel speeds for a {self.lim.G.shape[0]}-wheel platform"
        # the shapes and the times (a command handed over in-process is not decoded: checked here)
        if not (len(cmd.p) == len(cmd.v) == len(cmd.a) == len(cmd.Omega) == len(cmd.Omega_dot) == 3
                and len(cmd.q_WC) == 4):
            return "p, v, a, Omega, Omega_dot of 3 values and q_WC of 4 expected"
        if not (math.isfinite(cmd.t_s) and math.isfinite(cmd.horizon_t0_s) and math.isfinite(cmd.horizon_step_s)):
            return "control or horizon time not finite"
        if cmd.horizon_step_s > 0.0 and len(cmd.horizon) != HORIZON_SIZE:
            return f"a horizon of {len(cmd.horizon)} values, not {HORIZON_SIZE}"
        if not abs(sum(c * c for c in cmd.q_WC) - 1.0) <= 1e-6:
            return "attitude quaternion not of unit norm"
        # beyond any machine by orders of magnitude: not a command but a fault (and the
        # arithmetic of following it could overflow)
        # (not finite either: a command handed over in-process is not decoded)
        if _beyond(cmd.p + cmd.v + cmd.a + cmd.Omega + cmd.Omega_dot + cmd.wheels):
            for name, x in (("p", cmd.p), ("v", cmd.v), ("a", cmd.a), ("Omega", cmd.Omega),
                            ("Omega_dot", cmd.Omega_dot), ("wheels", cmd.wheels)):
                if _beyond(x):
                    m = max(abs(v) for v in x if not abs(v) <= MAX_MAGNITUDE)
                    return f"{name} {m:.3g} beyond any machine (> {MAX_MAGNITUDE:g})"
        if cmd.horizon_step_s > 0.0:
            span = HORIZON_NODES * cmd.horizon_step_s
            if not (0.5 * self.dt <= cmd.horizon_step_s <= 1.0):
                return f"horizon step {cmd.horizon_step_s:.3g} s outside [{0.5 * self.dt:.3g}, 1] s"
            if not (cmd.t_s - span <= cmd.horizon_t0_s <= cmd.t_s + 1e-9):
                return f"horizon starts at {cmd.horizon_t0_s:.6g} s, not within {span:.3g} s before the command"
            if _beyond(cmd.horizon):
                m = max(abs(v) for v in cmd.horizon if not abs(v) <= MAX_MAGNITUDE)
                return f"horizon value {m:.3g} beyond any machine"
        return None

    def on_payload(self, payload: bytes, now: float, wall_ns: int) -> ActuatorCommand | None:
        """A raw motion command off the wire (see :meth:`on_command`)."""
        try:
            cmd = MotionCommand.decode(payload)
        except DecodeError as err:
            self.counters["decode_errors"] += 1
            self.events.append(f"decode_errors: {err}")
            return None
        return self.on_command(cmd, now, wall_ns)

    def on_command(self, cmd: MotionCommand, now: float, wall_ns: int) -> ActuatorCommand | None:
        """Follow one motion command; the actuator command to send, or None (refused, or
        braking: the watchdog sends then)."""
        why = self.invalid(cmd)
        if why is not None:
            self.counters["invalid_commands"] += 1
            self.events.append(f"invalid_commands: {why}")
            return None
        if not self.follower.admit(cmd.header, now):
            return None
        if self.estop or cmd.flags & F_ESTOP:
            # the watchdog brakes and holds from where the drives are, until both the
            # e-stop and cueing's own braking are over
            return None
        behind = self.t_s - cmd.t_s
        if self.played_until is not None and cmd.header.stream_id == self._followed_stream and \
                -1e-9 <= behind <= self.ride_through_s + LATE_SLACK_PERIODS * self.dt:
            # late: the drives are past its time already (played out of the plan, or held):
            # following it would step time back. Its horizon is the plan if it reaches
            # further, and the ride waits for the next command, the stream being alive
            if self.played_until is not None:
                if self.ride_through_s > 0 and cmd.horizon_step_s > 0.0 and \
                        _horizon_end(cmd) > self._plan_end + 1e-9:
                    self._take_plan(cmd)
                self._next_ride = max(self._next_ride, now + REANCHOR_PERIODS * self.dt)
            self.counters["late_commands"] += 1
            return None
        self._followed_stream = cmd.header.stream_id
        self._take_plan(cmd)
        if self.played_until is not None:
            self._ride_over(now, "commands back")
        self._c[:] = (*cmd.p, *cmd.v, *cmd.a, *cmd.Omega, *cmd.Omega_dot)
        lim_g, lim_s = self._step(self._c)
        self.t_s = self._t_followed = cmd.t_s
        if self.holding and self.hold_event:
            self.events.append(f"commands back after braking and holding for "
                               f"{(now - (self.hold_since or now)) * 1e3:.0f} ms")
        self.holding, self.hold_since, self.hold_event = False, None, False
        self.last_cmd = now
        self._next_ride = now + LATE_PERIODS * self.dt
        self.commands_seen += 1
        flags = cmd.flags & ~F_HELD
        if lim_s:
            flags |= F_WHEEL_LIMITED
            self.counters["sphere_limited"] += 1
        if lim_g:
            flags |= F_LIMITED
            self.counters["gantry_limited"] += 1
        if cmd.source_seq != self._latency_seq:
            self._latency_seq = cmd.source_seq
            self.latency_us.append((wall_ns - cmd.source_stamp_ns) / 1000.0)
        self._next_hold = now + self.dt
        return self._actuator(flags, cmd.source_seq, cmd.source_stamp_ns, wall_ns)

    # -- riding through a late command ------------------------------------------------------------

    @property
    def ride_through_s(self) -> float:
        return self.cfg.stages.ride_through_s

    def _take_plan(self, cmd: MotionCommand) -> None:
        """The command's setpoint and the part of its horizon after it, as the plan (made
        when a tick first rides on it: :meth:`_make_plan`)."""
        end = _horizon_end(cmd)
        ahead = self.ride_through_s > 0 and cmd.horizon_step_s > 0.0 and end > cmd.t_s + 1e-9
        self._plan_cmd = cmd
        self.plan_n = 1 + ahead  # 2: at least one row ahead (the count is known once it is made)
        self._plan_end = end if ahead else cmd.t_s
        self._plan_meta = (cmd.flags & ~(F_HELD | F_RIDE_THROUGH), cmd.source_seq, cmd.source_stamp_ns)

    def _make_plan(self) -> None:
        cmd, self._plan_cmd = self._plan_cmd, None
        if cmd is None:
            return
        P = self.plan
        P[0, 0] = cmd.t_s
        P[0, 1:10] = (*cmd.p, *cmd.v, *cmd.a)
        P[0, 10:16] = (*cmd.Omega, *cmd.Omega_dot)
        n = 1
        if self.plan_n > 1:
            nodes = cmd.horizon_nodes()
            assert nodes is not None
            ahead = nodes[nodes[:, 0] > cmd.t_s + 1e-9]
            P[1:1 + len(ahead)] = ahead
            n += len(ahead)
        self.plan_n = n

    def _plan_at(self, t: float) -> np.ndarray | None:
        """The plan's setpoint at control time t (linear between its rows), None past it."""
        self._make_plan()
        P, n = self.plan, self.plan_n
        if n < 2 or t > P[n - 1, 0] + 1e-9:
            return None
        j = int(np.searchsorted(P[:n, 0], t))
        if j == 0:
            return P[0, 1:].copy()
        w = (t - P[j - 1, 0]) / (P[j, 0] - P[j - 1, 0])
        return (1.0 - w) * P[j - 1, 1:] + w * P[j, 1:]

    def _ride_over(self, now: float, why: str) -> None:
        if self.ride_ticks >= LOG_RIDE_TICKS:
            n = self.counters["long_ride_throughs"] = self.counters["long_ride_throughs"] + 1
            if n <= 5 or n % 100 == 0:
                self.events.append(f"late motion commands: {self.ride_ticks} ticks ridden through on the horizon "
                                   f"({(now - (self.ride_since or now)) * 1e3:.0f} ms), {why} (x{n})")
        self.played_until, self.ride_since, self.ride_ticks = None, None, 0

    def _ride(self, now: float, wall_ns: int) -> ActuatorCommand | None:
        """One tick played out of the plan, within the limits; None when the plan is over
        (or this period is played already)."""
        t = self.t_s + self.dt
        sp = self._plan_at(t)
        if sp is None:  # played out: quiet until the watchdog's timeout
            self.plan_n, self._plan_end = 1, self.plan[0, 0]
            return None
        if self.played_until is None:
            self.ride_since = now
            self.counters["ride_throughs"] += 1
        lim_g, lim_s = self._step(sp[:SETPOINT_SIZE])
        self.t_s = self.played_until = t
        self.ride_ticks += 1
        self.counters["ride_through_ticks"] += 1
        self._next_ride = max(self._next_ride + self.dt, now)  # late: one tick, never a burst
        flags, src_seq, src_stamp = self._plan_meta
        flags |= F_RIDE_THROUGH | (F_WHEEL_LIMITED if lim_s else 0) | (F_LIMITED if lim_g else 0)
        return self._actuator(flags, src_seq, src_stamp, wall_ns)

    # -- the watchdog --------------------------------------------------------------------------

    def must_hold(self, now: float) -> bool:
        """Brake and hold now: the e-stop, or no valid command for the ride-through (the
        timeout for a command without a horizon), or the plan played out."""
        if self.estop or self.last_cmd is None or self.holding:
            return True
        return now - self.last_cmd > self.cfg.stages.command_timeout_ms * 1e-3

    def _may_ride(self, now: float) -> bool:
        """A plan to ride through on, and no followed command for no longer than the
        ride-through (past it, or past the plan, the drives wait for the watchdog)."""
        return (self.ride_through_s > 0 and self.plan_n > 1 and self.last_cmd is not None
                and now - self.last_cmd <= self.ride_through_s)

    def next_wake(self, now: float) -> float:
        """When :meth:`watchdog` wants to run next [s]."""
        if self.must_hold(now):
            return max(self._next_hold, now)
        timeout = (self.last_cmd or now) + self.cfg.stages.command_timeout_ms * 1e-3 + 1e-4
        if self._may_ride(now):
            return min(max(self._next_ride, now), timeout)
        return timeout

    def watchdog(self, now: float, wall_ns: int) -> ActuatorCommand | None:
        """While commands flow: nothing. A command late: a tick ridden through on the plan.
        Past the ride-through, or under e-stop: one tick of braking to rest (gantry and
        sphere at their limits) and holding there, flagged HELD, at the control rate."""
        if not self.must_hold(now):
            if self._may_ride(now) and now >= self._next_ride:
                return self._ride(now, wall_ns)
            return None
        if now < self._next_hold:
            return None
        self._next_hold = max(self._next_hold + self.dt, now)  # late: one tick, never a burst
        if self.played_until is not None:
            self._ride_over(now, "then held")
        self.plan_n, self._plan_cmd, self._plan_end = 0, None, -math.inf
        moving = not self.s.at_rest()
        if not self.holding:
            self.holding, self.hold_since = True, now
            if moving or self.estop:  # at rest with nothing commanded yet: nothing brakes
                self.hold_event = True
                self.counters["holds"] += 1
                quiet = self.ride_through_s if self.ride_through_s > 0 else self.cfg.stages.command_timeout_ms * 1e-3
                why = "e-stop" if self.estop else f"no valid motion command for {quiet * 1e3:.0f} ms"
                self.events.append(f"{why}: braking to rest and holding")
        self._c[:] = 0.0
        self._c[0:3] = self.s.p  # stay where the gantry is, at rest
        self._step(self._c)
        for x in (self.s.v, self.s.a, self.s.Omega, self.s.Omega_dot):
            x[np.abs(x) < 1e-12] = 0.0
        self.t_s += self.dt
        return self._actuator(F_HELD | (F_ESTOP if self.estop else 0), 0, 0, wall_ns)

    # -- what the drives hold --------------------------------------------------------------------

    def state(self) -> dict:
        """The platform state the drives hold (for a restarted or released cueing stage)."""
        return {"t_s": self.t_s, **self.s.as_dict(), "holding": self.holding, "estop": self.estop,
                "commands_seen": self.commands_seen, "restored": self.restored}

    def status(self) -> dict:
        return {"holding": self.holding, "commands_seen": self.commands_seen, "gaps": self.follower.gaps,
                "at_rest": self.s.at_rest(), "stream": self.follower.stream_id,
                "counters": {**self.counters, **self.follower.counters}}
