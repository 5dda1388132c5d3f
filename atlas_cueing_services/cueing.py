"""The cueing stage: a thin adapter around ``atlas_cueing.runtime.CueingController``.

It owns the zenoh session and the timing: vehicle states arrive on a thread of their own
(the newest first when behind) and go to the controller (a tick runs right there when the
controller says one may, saving a thread hand-off of latency); a loop sleeps to the
controller's deadline and runs the tick that no input brought early. A config change is
designed in the stage's design process (``design_worker``: ``prepare``, 150-450 ms of
filter design, asked for by a worker thread that waits without the GIL) and swapped in
under the lock between two ticks (``apply``, microseconds): a live retune never stalls
the control path.
"""

from __future__ import annotations

import json
import queue
import random
import sys
import threading
import time
from collections.abc import Callable

import zenoh

from atlas_cueing import keys
from atlas_cueing.config import PlatformConfig
from atlas_cueing.engine import CueingEngine
from atlas_cueing.messages import MotionCommand
from atlas_cueing.runtime import CueingController

from .design_worker import designer
from .mpc_worker import ThreadSolver
from .priority import background_thread_priority
from .stage import Stage, sleep_until
from .zsession import binary_publisher

STATE_QUERY_TIMEOUT_S = 0.5
#: Vehicle states waiting to be taken, at most (0.26 s at 1 kHz): behind by more, the oldest
#: are dropped (``Stage.subscribe_latest``).
VEHICLE_STATE_RING = 256


class CueingStage(Stage):
    name = "cueing"
    realtime = True

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        # the mpc mode's plans are solved in a worker (idle in the other modes)
        engine = CueingEngine(self.cfg, mpc_solver=ThreadSolver(self.cfg.stages.nice,
                                                                 self.cfg.stages.realtime_priority))
        engine.warm_up()
        self.ctrl = CueingController(self.cfg, random.getrandbits(32), engine)
        self.lock = threading.Lock()
        self.retune_q: queue.Queue[PlatformConfig | None] = queue.Queue()
        #: In a fused control process: the drive side, handed every command in-process
        #: (``control.ControlProcess``); the command is published all the same.
        self.drive: Callable[[MotionCommand], None] | None = None

    def open(self, session: zenoh.Session | None = None) -> None:
        super().open(session)
        assert self.session is not None
        self.pub = binary_publisher(self.session, self.pid, keys.MOTION_COMMAND)
        self.sub = self.subscribe_latest(keys.key(self.pid, keys.VEHICLE_STATE), self._on_sample,
                                         VEHICLE_STATE_RING, "vehicle-state")
        threading.Thread(target=self._retune_worker, name="retune", daemon=True).start()

    # -- input -------------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Runs on the vehicle-state thread."""
        payload = sample.payload.to_bytes()
        with self.lock:
            now = time.monotonic()
            self.ctrl.on_payload(payload, now)
            if self.ctrl.early_tick_due(now):
                cmd = self.ctrl.tick(now, time.time_ns())
                if cmd is not None:
                    self._send(cmd)

    def _send(self, cmd: MotionCommand) -> None:
        if self.drive is not None:
            self.drive(cmd)
        self.pub.put(cmd.encode())
        self.count_output()

    # -- the drives' state -----------------------------------------------------------------

    def query_drives(self) -> dict | None:
        """The state the kinematics stage holds (JSON of ``platform/state``), or None."""
        assert self.session is not None
        try:
            for reply in self.session.get(keys.key(self.pid, keys.PLATFORM_STATE), timeout=STATE_QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
        except (zenoh.ZError, ValueError) as err:
            self.error("state_query", str(err))
        return None

    # -- live config and e-stop -------------------------------------------------------------

    def on_config(self, cfg: PlatformConfig) -> None:
        """Queue the design work for the worker (newest first); never blocks a tick."""
        self.retune_q.put(cfg)

    def _retune_worker(self) -> None:
        while not self.stop_event.is_set():
            try:
                cfg = self.retune_q.get(timeout=0.2)
            except queue.Empty:
                continue
            while True:  # only the newest of a burst is designed
                try:
                    cfg = self.retune_q.get_nowait()
                except queue.Empty:
                    break
            if cfg is None or self.stop_event.is_set():
                continue
            background_thread_priority(cfg.stages.nice)  # a design is not control-path work
            try:
                prepared = designer(cfg.stages.nice).prepare(cfg)  # in the design process
            except ValueError as err:
                self.error("config_refused", f"design failed: {err}")
                continue
            with self.lock:
                self.ctrl.apply(prepared)

    def on_estop(self, on: bool) -> None:
        drives = None if on else self.query_drives()
        with self.lock:
            self.ctrl.on_estop(on, drives)

    # -- the loop --------------------------------------------------------------------------

    def extra_status(self) -> dict:
        with self.lock:
            st = self.ctrl.status()
            lat = self.ctrl.latency_us
            for x in lat:
                self.latency.add(x)
            lat.clear()
            self.log_events(self.ctrl.events)
        st["counters"] = {**self.counters, **st["counters"]}
        return st

    def run(self) -> None:
        # the other threads (status, the mpc worker's Python around a solve) hold the GIL in
        # slices: keep them short, so a tick waits at most about a millisecond for one
        sys.setswitchinterval(0.0005)
        drives = self.query_drives()
        with self.lock:
            self.ctrl.start(time.monotonic(), drives)
        while not self.stop_event.is_set():
            sleep_until(self.ctrl.deadline, self.stop_event)
            with self.lock:
                now = time.monotonic()
                cmd = self.ctrl.on_timer(now, time.time_ns())
                if cmd is not None:
                    self._send(cmd)
            self.maybe_publish_status(now)
