"""The source stage: vehicle state from JSBSim (default) or a CSV replay, published on
``atlas/<id>/vehicle/state`` at the sim rate, paced in real time or as fast as possible."""

from __future__ import annotations

import random
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from atlas_cueing import keys
from atlas_cueing.messages import Header, VehicleState
from atlas_cueing.vehicle_sources import JSBSimVehicle, Sample, replay_samples

from .stage import Stage, sleep_until
from .zsession import binary_publisher


class SourceStage(Stage):
    name = "source"

    def __init__(self, *args, state_dir: Path | None = None, **kw) -> None:
        super().__init__(*args, **kw)
        self.stream_id = random.getrandbits(32)
        self.seq = 0
        self.state_dir = state_dir or Path(tempfile.mkdtemp(prefix="atlas-jsbsim-"))
        self.vehicle: JSBSimVehicle | None = None

    def open(self, session: zenoh.Session | None = None) -> None:
        super().open(session)
        assert self.session is not None
        self.pub = binary_publisher(self.session, self.pid, keys.VEHICLE_STATE)

    def samples(self) -> Iterator[Sample]:
        sc = self.cfg.source
        if sc.kind == "replay":
            if not sc.replay_file:
                raise ValueError("source.replay_file: the replay source needs a vehicle CSV")
            yield from replay_samples(sc.replay_file, loop=True)
            return
        self.vehicle = JSBSimVehicle(sc, self.state_dir / "jsbsim")
        while True:
            yield self.vehicle.step()

    def publish(self, s: Sample) -> None:
        h = Header(self.pid, self.stream_id, self.seq, time.time_ns())
        self.pub.put(VehicleState(h, s.t, s.f_B, s.w_B, s.q_NB).encode())
        self.seq += 1
        self.count_output()

    def extra_status(self) -> dict:
        out = {"kind": self.cfg.source.kind, "seq": self.seq}
        if self.vehicle is not None:
            out["jsbsim_resets"] = self.vehicle.resets
        return out

    def run(self) -> None:
        realtime = self.cfg.source.realtime
        t0_wall: float | None = None
        t0_sim = 0.0
        for s in self.samples():
            if self.stop_event.is_set():
                break
            if realtime:
                if t0_wall is None:
                    t0_wall, t0_sim = time.monotonic(), s.t
                sleep_until(t0_wall + (s.t - t0_sim), self.stop_event)
            self.publish(s)
            self.maybe_publish_status()
