"""The kinematics stage: motion commands in, actuator commands out.

For each motion command, as it arrives (no extra tick of delay):

* gantry axes: the command passes the drive-side check (``workspace.follow_axis``): a
  reachable command passes through exactly, anything else is tracked within the limits;
* sphere: wheel speeds omega = G Omega from this stage's own geometry (exact no-slip
  inverse kinematics); Omega is limited, its direction kept, so that no wheel exceeds its
  acceleration or speed limit.

The stage brings the platform to rest at its limits and holds it (``safety.Limits.brake``,
published at the control rate) when no valid command has come for ``stages.command_timeout_ms``
(the cueing stage died, or sends garbage) and while the e-stop is engaged; the state it
holds is served on ``atlas/<id>/platform/state``, so a restarted or released cueing stage
resumes from it without a jump.
"""

from __future__ import annotations

import json
import random
import threading
import time

import numpy as np
import zenoh

from atlas_cueing import keys
from atlas_cueing.config import PlatformConfig
from atlas_cueing.messages import (
    F_ESTOP,
    F_HELD,
    F_WHEEL_LIMITED,
    ActuatorCommand,
    Header,
    MotionCommand,
    SequenceGate,
)
from atlas_cueing.safety import Limits, PlatformState, integrate_attitude

from .stage import Stage, sleep_until
from .zsession import binary_publisher


class KinematicsStage(Stage):
    name = "kinematics"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.lock = threading.Lock()
        self.limits = Limits(self.cfg)
        self.dt = self.limits.dt
        scratch = PlatformState.home()  # compile the braking path now, not in an emergency
        self.limits.follow(scratch, np.zeros(3), np.zeros(3), np.zeros(3))
        self.limits.brake(scratch)
        self.state = PlatformState.home()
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

    # -- live config, e-stop, state queries ----------------------------------------------------

    def on_config(self, cfg: PlatformConfig) -> None:
        with self.lock:
            self.limits = Limits(cfg)

    def on_estop(self, on: bool) -> None:
        if on:
            with self.lock:
                self.counters["estops"] += 1

    def on_query(self, query: zenoh.Query) -> None:
        with self.lock:
            body = json.dumps({"t_s": self.t_s, **self.state.as_dict(), "holding": self.holding,
                               "estop": self.estop, "commands_seen": self.commands_seen})
        query.reply(keys.key(self.pid, keys.PLATFORM_STATE), body, encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- commands --------------------------------------------------------------------------

    def invalid(self, cmd: MotionCommand) -> str | None:
        """Why a motion command must not reach the drives, or None."""
        lim = self.limits
        if len(cmd.wheels) != lim.G.shape[0]:
            return f"{len(cmd.wheels)} wheel speeds for a {lim.G.shape[0]}-wheel platform"
        for name, x, bound in (("position", cmd.p, lim.P), ("velocity", cmd.v, lim.V),
                               ("acceleration", cmd.a, lim.A)):
            if any(abs(x[i]) > bound[i] * (1 + 1e-9) for i in range(3)):
                return f"gantry {name} {[round(v, 4) for v in x]} beyond the limits {bound.tolist()}"
        if abs(sum(c * c for c in cmd.q_WC) - 1.0) > 1e-6:
            return "attitude quaternion not of unit norm"
        return None

    def on_command(self, sample: zenoh.Sample) -> None:
        cmd = self.receive(MotionCommand.decode, sample.payload.to_bytes(), self.gate, "motion command")
        if cmd is None:
            return
        with self.lock:
            why = self.invalid(cmd)
            if why is not None:
                self.error("invalid_commands", why)
                return
            if self.estop or cmd.flags & F_ESTOP:
                # the watchdog brakes and holds, from where the drives are, until both the
                # e-stop and the cueing stage's own braking are over
                return
            self.follow(cmd)

    def follow(self, cmd: MotionCommand) -> None:
        s, lim = self.state, self.limits
        lim.follow(s, cmd.p, cmd.v, cmd.a)
        Om_prev = s.Omega
        s.Omega, limited = lim.limit_sphere_rate(Om_prev, np.asarray(cmd.Omega))
        # the commanded attitude, unless the sphere rate had to be limited: then our own
        s.q = integrate_attitude(s.q, s.Omega, self.dt) if limited else np.asarray(cmd.q_WC)
        self.t_s = cmd.t_s
        self.last_cmd = time.monotonic()
        self.commands_seen += 1
        self.holding = False
        self.publish(Om_prev, cmd.flags | (F_WHEEL_LIMITED if limited else 0), cmd.source_seq, cmd.source_stamp_ns)
        if cmd.source_seq != self.latency_seq:
            self.latency_seq = cmd.source_seq
            self.latency.add((time.time_ns() - cmd.source_stamp_ns) / 1000.0)

    def publish(self, Om_prev: np.ndarray, flags: int, src_seq: int, src_stamp: int) -> None:
        s, G = self.state, self.limits.G
        h = Header(self.pid, self.stream_id, self.seq, time.time_ns())
        msg = ActuatorCommand(h, src_seq, src_stamp, self.t_s, tuple(s.p), tuple(s.v), tuple(s.a), flags,
                              tuple(G @ s.Omega), tuple(G @ ((s.Omega - Om_prev) / self.dt)))
        self.pub.put(msg.encode())
        self.seq += 1
        self.count_output()

    def brake_tick(self) -> None:
        """No commands, or e-stop: decelerate gantry and sphere to rest, hold there."""
        with self.lock:
            if not self.holding:
                self.holding = True
                self.counters["holds"] += 1
                why = "e-stop" if self.estop else \
                    f"no valid motion command for {self.cfg.stages.command_timeout_ms:.0f} ms"
                self.log.warning("%s: braking to rest and holding", why)
            Om_prev = self.state.Omega.copy()
            self.limits.brake(self.state)
            self.t_s += self.dt
            self.publish(Om_prev, F_HELD | (F_ESTOP if self.estop else 0), 0, 0)

    def extra_status(self) -> dict:
        return {"holding": self.holding, "commands_seen": self.commands_seen, "gaps": self.gate.gaps,
                "at_rest": self.state.at_rest()}

    def run(self) -> None:
        """The watchdog: looks in every 5 ms while commands flow; while they do not (or
        while the e-stop is engaged) it brakes and holds at the control rate."""
        deadline = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            if self.estop or now - self.last_cmd > self.cfg.stages.command_timeout_ms * 1e-3:
                self.brake_tick()
                deadline += self.dt
            else:
                deadline = max(deadline + self.dt, now + 0.005 - self.dt)
            if now - deadline > 0.05:
                deadline = now
            self.maybe_publish_status(now)
            sleep_until(deadline, self.stop_event)
