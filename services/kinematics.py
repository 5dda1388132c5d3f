"""The kinematics stage: motion commands in, actuator commands out.

For each motion command, as it arrives (no extra tick of delay):

* gantry axes: the command passes the drive-side check (``workspace.follow_axis``): a
  reachable command passes through exactly, anything else is tracked within the limits;
* sphere: wheel speeds omega = G Omega from this stage's own geometry (exact no-slip
  inverse kinematics); the change of Omega is limited so that no wheel exceeds its
  acceleration limit, Omega itself so that none exceeds its speed limit (the direction of
  rotation is kept: wheels are never limited one by one, which would make them fight).

A watchdog brings the platform to rest at its limits when no valid command has come for
``COMMAND_TIMEOUT_S`` (the cueing stage died, or sends garbage), and holds it; the state
it holds is served on ``atlas/<id>/platform/state`` so a restarted cueing stage resumes
from it without a jump.
"""

from __future__ import annotations

import json
import random
import threading
import time

import numpy as np
import zenoh

from atlas_cueing import keys
from atlas_cueing.frames import qexp, qmul, qnormalize
from atlas_cueing.kinematics import geometry_from_config
from atlas_cueing.messages import (
    F_HELD,
    F_WHEEL_LIMITED,
    ActuatorCommand,
    DecodeError,
    Header,
    MotionCommand,
    SequenceGate,
)
from atlas_cueing.workspace import follow_axis

from .stage import Stage, sleep_until
from .zsession import binary_publisher

COMMAND_TIMEOUT_S = 0.02


class KinematicsStage(Stage):
    name = "kinematics"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.geometry = geometry_from_config(self.cfg.geometry)
        self.G = self.geometry.G
        self.dt = 1.0 / self.cfg.rates.control_hz
        lim = self.cfg.gantry.limits
        self.P, self.V = np.array(lim.position_m), np.array(lim.velocity_m_s)
        self.A, self.J = np.array(lim.acceleration_m_s2), np.array(lim.jerk_m_s3)
        wn = self.cfg.gantry.track_wn_rad_s
        self.kp, self.kv = wn * wn, 2 * wn
        self.lock = threading.Lock()
        # the state the drives are in
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self.Omega = np.zeros(3)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.t_s = 0.0
        self.last_cmd = time.monotonic()
        self.commands_seen = 0
        self.holding = False
        self.gate = SequenceGate()
        self.stream_id = random.getrandbits(32)
        self.seq = 0
        self.latency_seq = -1
        self.pub = binary_publisher(self.session, self.pid, keys.ACTUATOR_COMMAND)
        self.sub = self.session.declare_subscriber(keys.key(self.pid, keys.MOTION_COMMAND), self.on_command)
        self.queryable = self.session.declare_queryable(keys.key(self.pid, keys.PLATFORM_STATE), self.on_query)

    # -- the platform state, for a restarting cueing stage ---------------------------------------

    def state(self) -> dict:
        return {"t_s": self.t_s, "p": self.p.tolist(), "v": self.v.tolist(), "a": self.a.tolist(),
                "q_WC": self.q.tolist(), "Omega": self.Omega.tolist(), "holding": self.holding,
                "commands_seen": self.commands_seen}

    def on_query(self, query: zenoh.Query) -> None:
        with self.lock:
            body = json.dumps(self.state())
        query.reply(keys.key(self.pid, keys.PLATFORM_STATE), body, encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- commands --------------------------------------------------------------------------

    def valid(self, cmd: MotionCommand) -> str | None:
        """Why a motion command must not reach the drives, or None."""
        if len(cmd.wheels) != self.geometry.n:
            return f"{len(cmd.wheels)} wheel speeds for a {self.geometry.n}-wheel platform"
        tol = 1e-9
        for name, x, lim in (("position", cmd.p, self.P), ("velocity", cmd.v, self.V),
                             ("acceleration", cmd.a, self.A)):
            if np.any(np.abs(x) > lim * (1 + tol)):
                return f"gantry {name} {np.round(x, 4).tolist()} beyond the limits {lim.tolist()}"
        if abs(np.linalg.norm(cmd.q_WC) - 1.0) > 1e-6:
            return "attitude quaternion not of unit norm"
        return None

    def on_command(self, sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        try:
            cmd = MotionCommand.decode(sample.payload.to_bytes())
        except DecodeError as err:
            self.error("decode_errors", str(err))
            return
        if cmd.header.platform_id != self.pid:
            self.error("foreign_platform", f"motion command of platform {cmd.header.platform_id!r}")
            return
        if not self.gate.admit(cmd.header):
            self.counters["out_of_order"] += 1
            return
        why = self.valid(cmd)
        if why is not None:
            self.error("invalid_commands", why)
            return
        with self.lock:
            self.apply(np.asarray(cmd.p), np.asarray(cmd.v), np.asarray(cmd.a), np.asarray(cmd.Omega),
                       np.asarray(cmd.q_WC), cmd.t_s, cmd.source_seq, cmd.source_stamp_ns, cmd.flags, rx)

    def apply(self, p_c, v_c, a_c, Om_c, q_c, t_s, src_seq, src_stamp, flags, rx_ns=None) -> None:
        for i in range(3):
            self.p[i], self.v[i], self.a[i], _ = follow_axis(
                self.p[i], self.v[i], self.a[i], p_c[i], v_c[i], a_c[i],
                self.P[i], self.V[i], self.A[i], self.J[i], self.kp, self.kv, self.dt)
        Om_prev = self.Omega
        Om, limited = self.limit_sphere_rate(Om_c)
        flags |= F_WHEEL_LIMITED if limited else 0
        if limited or flags & F_HELD:
            # integrate our own attitude when it is not the commanded one
            rv = Om * self.dt
            self.q = np.array(qnormalize(qmul(qexp(tuple(rv)), tuple(self.q))))
        else:
            self.q = q_c / np.linalg.norm(q_c)
        self.Omega = Om
        w = self.G @ Om
        dw = self.G @ ((Om - Om_prev) / self.dt)
        self.t_s = t_s
        if not flags & F_HELD:
            self.last_cmd = time.monotonic()
            self.commands_seen += 1
            self.holding = False
        h = Header(self.pid, self.stream_id, self.seq, time.time_ns())
        msg = ActuatorCommand(h, src_seq, src_stamp, t_s, tuple(self.p), tuple(self.v), tuple(self.a), flags,
                              tuple(w), tuple(dw))
        self.pub.put(msg.encode())
        self.seq += 1
        self.count_output()
        if rx_ns is not None and not flags & F_HELD and src_seq != self.latency_seq:
            self.latency_seq = src_seq
            self.latency.add((time.time_ns() - src_stamp) / 1000.0)

    def limit_sphere_rate(self, Om_c: np.ndarray) -> tuple[np.ndarray, bool]:
        """Omega within the wheels' acceleration and speed limits, direction kept."""
        d = self.cfg.drives
        dOm = Om_c - self.Omega
        acc = np.abs(self.G @ dOm).max() / self.dt
        limited = False
        if acc > d.max_wheel_accel_rad_s2:
            dOm = dOm * (d.max_wheel_accel_rad_s2 / acc)
            limited = True
        Om = self.Omega + dOm
        speed = np.abs(self.G @ Om).max()
        if speed > d.max_wheel_speed_rad_s:
            Om = Om * (d.max_wheel_speed_rad_s / speed)
            limited = True
        return Om, limited

    # -- watchdog --------------------------------------------------------------------------------

    def brake_tick(self) -> None:
        """No commands: decelerate the gantry and the sphere to rest within the limits."""
        with self.lock:
            if not self.holding:
                self.holding = True
                self.counters["holds"] += 1
                self.log.warning("no valid motion command for %.0f ms: braking to rest and holding",
                                 COMMAND_TIMEOUT_S * 1e3)
            self.apply(self.p, np.zeros(3), np.zeros(3), np.zeros(3), self.q, self.t_s + self.dt, 0, 0, F_HELD)

    def extra_status(self) -> dict:
        return {"holding": self.holding, "commands_seen": self.commands_seen, "gaps": self.gate.gaps}

    def run(self) -> None:
        """The watchdog: looks in every 5 ms while commands flow; when they stop, brakes and
        holds, publishing at the control rate."""
        deadline = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now - self.last_cmd > COMMAND_TIMEOUT_S:
                self.brake_tick()
                deadline += self.dt
            else:
                deadline = max(deadline + self.dt, now + 0.005 - self.dt)
            if now - deadline > 0.05:
                deadline = now
            self.maybe_publish_status(now)
            sleep_until(deadline, self.stop_event)
