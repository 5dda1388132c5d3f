"""The cueing stage: vehicle state in, motion commands out at the fixed control rate.

Each tick runs the core engine from the last conditioned input. A tick runs when new
input arrives (on zenoh's thread, no earlier than one period before its deadline) or at
its deadline: one tick a period on average, control time on the grid, and with input at
the control rate the ticks lock onto its arrivals instead of adding up to a period of
waiting to its latency. Ticks advance an
engine clock tau_k = tau_0 + k dt in step with the local monotonic clock; samples are
pushed in arrival order, each in engine time (vehicle time plus an offset that changes
only when the source restarts or returns from a stale period).

A stale source (no vehicle state for ``stages.source_timeout_ms``) blends the input to
neutral (1 g, no rotation) over ``stages.stale_blend_s``: the washout then brings the
platform home smoothly and within its limits. It resumes when data return.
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
from atlas_cueing.engine import CueingEngine
from atlas_cueing.frames import G0
from atlas_cueing.messages import (
    F_ESTOP,
    F_STALE_SOURCE,
    Header,
    MotionCommand,
    SequenceGate,
    VehicleState,
)
from atlas_cueing.safety import Limits, PlatformState

from .stage import Stage, sleep_until
from .zsession import binary_publisher

NEUTRAL = np.array([0.0, 0.0, -G0, 0.0, 0.0, 0.0])
STATE_QUERY_TIMEOUT_S = 0.5


class CueingStage(Stage):
    name = "cueing"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.engine = CueingEngine(self.cfg)
        self.engine.warm_up()
        self.dt = self.engine.dt
        self.lock = threading.Lock()
        self.deadline = time.monotonic()
        self.live = False  # ticks start in run(), once the platform state is known
        self.sub = self.session.declare_subscriber(keys.key(self.pid, keys.VEHICLE_STATE), self._on_sample)
        self.pub = binary_publisher(self.session, self.pid, keys.MOTION_COMMAND)
        self.gate = SequenceGate()
        self.stream_id = random.getrandbits(32)
        self.seq = 0
        self.tau0: float | None = None
        self.k = 0
        self.offset = 0.0  # engine time = vehicle time + offset
        self.last_pushed_t = -np.inf
        self.last_rx = 0.0
        self.src_seq = 0
        self.src_stamp = 0
        self.stale = False
        self.stale_since_tau = 0.0
        self.stale_from = NEUTRAL.copy()
        self.last_stale_push = -np.inf
        self.latency_seq = -1
        self.limits = Limits(self.cfg)
        self.braking: PlatformState | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Runs on zenoh's thread: take the sample in and, if the next tick may run now
        (no earlier than one period before its deadline), run it here, saving a thread
        hand-off of input latency."""
        rx = time.monotonic_ns()
        payload = sample.payload.to_bytes()
        with self.lock:
            self.handle(rx, payload)
            if self.live and self.engine.has_input and time.monotonic() >= self.deadline - self.dt:
                self.tick()

    @property
    def tau(self) -> float:
        assert self.tau0 is not None
        return self.tau0 + self.k * self.dt

    # -- restart: pick the platform up where the drives hold it ------------------------------

    def query_drives(self) -> dict | None:
        """The state the kinematics stage holds (JSON of ``platform/state``), or None."""
        try:
            for reply in self.session.get(keys.key(self.pid, keys.PLATFORM_STATE), timeout=STATE_QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
        except (zenoh.ZError, ValueError) as err:
            self.error("state_query", str(err))
        return None

    def preset_from_drives(self) -> None:
        """Start from where the drives hold the platform, if they have been driven."""
        st = self.query_drives()
        if st is not None and st.get("commands_seen", 0) > 0:
            self.engine.preset(st["q_WC"], st["p"], st["v"], st["a"], st["Omega"])
            self.log.info("resuming from the platform state held by the drives: p=%s", st["p"])

    # -- input -----------------------------------------------------------------------------

    def handle(self, rx_ns: int, payload: bytes) -> None:
        streams = self.gate.new_streams
        vs = self.receive(VehicleState.decode, payload, self.gate, "vehicle state")
        if vs is None:
            return
        new_stream = self.gate.new_streams != streams and streams > 0
        if self.tau0 is None:
            self.tau0 = vs.t_s
            self.offset = 0.0
        elif new_stream or self.stale or vs.t_s + self.offset <= self.last_pushed_t:
            # a restarted source, data back after a stale period, or time that went back:
            # map this sample onto the engine clock now; the conditioner fades into it
            self.offset = self.tau - vs.t_s
            self.log.info("source %s: re-anchored vehicle time (offset %.3f s)",
                          "restarted" if new_stream else "resumed", self.offset)
        t = vs.t_s + self.offset
        if t <= self.last_pushed_t:
            self.counters["time_not_increasing"] += 1
            return
        self.engine.push(t, np.asarray(vs.f_B), np.asarray(vs.w_B), np.asarray(vs.q_NB))
        self.last_pushed_t = t
        self.last_rx = rx_ns * 1e-9
        self.src_seq, self.src_stamp = vs.header.seq, vs.header.stamp_ns
        self.counters["received"] += 1
        if self.stale:
            self.stale = False
            self.log.info("source back: cueing resumes")

    def check_stale(self, now: float) -> None:
        if self.stale or not self.engine.has_input:
            return
        if now - self.last_rx > self.cfg.stages.source_timeout_ms * 1e-3:
            self.stale = True
            self.stale_since_tau = self.tau
            self.stale_from = self.engine._u[:6].copy()
            self.counters["stale_events"] += 1
            self.log.warning("no vehicle state for %.0f ms: washing out to home", self.cfg.stages.source_timeout_ms)

    def push_neutral(self) -> None:
        """While stale: the input blends linearly to neutral, a sample every 10 ms."""
        tau = self.tau
        if tau - self.last_stale_push < 0.01 or tau <= self.last_pushed_t:
            return
        s = min(1.0, (tau - self.stale_since_tau) / self.cfg.stages.stale_blend_s)
        z = (1 - s) * self.stale_from + s * NEUTRAL
        q = self.engine._u[6:10] / np.linalg.norm(self.engine._u[6:10])
        self.engine.push(tau, z[:3], z[3:], q)
        self.last_pushed_t = tau
        self.last_stale_push = tau

    # -- the loop --------------------------------------------------------------------------

    def extra_status(self) -> dict:
        return {"stale": self.stale, "tau_s": self.tau if self.tau0 is not None else None,
                "gaps": self.gate.gaps, "seq": self.seq, "clamps": self.engine.clamp_count}

    def run(self) -> None:
        """Deadline ticks: whenever no input came to run tick k early, it runs at its
        deadline, from the extrapolated input (or the neutral one when stale)."""
        self.preset_from_drives()
        with self.lock:
            self.deadline = time.monotonic()
            self.live = True
        while not self.stop_event.is_set():
            sleep_until(self.deadline, self.stop_event)
            with self.lock:
                now = time.monotonic()
                if now >= self.deadline and self.engine.has_input:
                    self.check_stale(now)
                    if self.stale:
                        self.push_neutral()
                    self.tick()
                elif not self.engine.has_input:
                    self.deadline = now + self.dt
                if now - self.deadline > 0.05:
                    self.counters["overruns"] += 1
                    self.deadline = now
            self.maybe_publish_status(now)

    # -- live config and e-stop -------------------------------------------------------------

    def on_config(self, cfg: PlatformConfig) -> None:
        with self.lock:
            self.engine.reconfigure(cfg)
            self.limits = Limits(cfg)

    def on_estop(self, on: bool) -> None:
        """Released: resume from where the drives brought the platform to rest (their brake
        and ours ran apart), not from our own braking state."""
        if on:
            return
        st = self.query_drives()
        if st is not None:
            with self.lock:
                self.braking = PlatformState(np.array(st["p"]), np.array(st["v"]), np.array(st["a"]),
                                             np.array(st["q_WC"]), np.array(st["Omega"]))

    def brake_row(self) -> np.ndarray:
        """E-stop: bring the commanded motion to rest at the limits, from where it was."""
        if self.braking is None:
            q, p, v, a, Om = self.engine.pose()
            self.braking = PlatformState(p, v, a, q, Om)
        s = self.braking
        self.limits.brake(s)
        G = self.limits.G
        return np.concatenate([s.p, s.v, s.a, s.q, s.Omega, np.zeros(3), G @ s.Omega])

    def tick(self) -> None:
        """One control tick (caller holds the lock); the next deadline moves one period."""
        tau = self.tau
        flags = F_STALE_SOURCE if self.stale else 0
        if self.estop:
            row = self.brake_row()
            flags |= F_ESTOP
        else:
            if self.braking is not None:  # released: resume from where the brake left it
                s = self.braking
                self.engine.preset(s.q, s.p, s.v, s.a, s.Omega)
                self.braking = None
                self.log.info("e-stop released: cueing resumes from rest")
            row = self.engine.tick(tau)
        h = Header(self.pid, self.stream_id, self.seq, time.time_ns())
        self.pub.put(MotionCommand.from_row(h, self.src_seq, self.src_stamp, tau, row, flags).encode())
        if not self.stale and self.src_seq != self.latency_seq:
            # latency of the first command computed from each vehicle state
            self.latency_seq = self.src_seq
            self.latency.add((time.time_ns() - self.src_stamp) / 1000.0)
        self.seq += 1
        self.k += 1
        self.deadline += self.dt
        self.count_output()
