"""Vehicle sources: JSBSim flying a scripted sequence, and CSV replay.

A source yields samples (t [s], f_B [m/s^2], w_B [rad/s], q_NB scalar first) in the
project's conventions: body axes x fwd, y right, z down; level flight f_z = -9.80665.
JSBSim's ``accelerations/a-pilot-{x,y,z}-ft_sec2`` is exactly this specific force at the
pilot, in ft/s^2.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import SourceConfig
from .frames import quaternion_from_euler

FT = 0.3048  # m per ft
log = logging.getLogger("atlas_cueing.source")


@dataclass(frozen=True)
class Sample:
    t: float
    f_B: tuple[float, float, float]
    w_B: tuple[float, float, float]
    q_NB: tuple[float, float, float, float]


@dataclass(frozen=True)
class Segment:
    """One leg of the scripted flight: hold bank and pitch [deg] with a throttle, or roll."""

    name: str
    duration_s: float
    bank_deg: float = 0.0
    pitch_deg: float = 2.0
    throttle: float | None = None  # None: the trimmed throttle
    roll: bool = False


#: Climbs, turns and a roll, balanced in altitude, flown in a loop.
FLIGHT_SCRIPT = (
    Segment("level", 8.0),
    Segment("climb", 12.0, pitch_deg=8.0, throttle=1.0),
    Segment("level", 6.0),
    Segment("left turn", 16.0, bank_deg=-30.0, pitch_deg=3.0),
    Segment("right turn", 16.0, bank_deg=30.0, pitch_deg=3.0),
    Segment("level", 5.0),
    Segment("aileron roll", 7.0, pitch_deg=4.0, roll=True),
    Segment("descent", 12.0, pitch_deg=-3.0, throttle=0.3),
    Segment("level", 6.0),
)


class ScriptedPilot:
    """A PD attitude autopilot that flies :data:`FLIGHT_SCRIPT`, forever."""

    def __init__(self, throttle_trim: float) -> None:
        self.throttle_trim = throttle_trim
        self.t_seg = 0.0
        self.i = 0
        self.roll_done = 0.0

    @property
    def segment(self) -> Segment:
        return FLIGHT_SCRIPT[self.i]

    def command(self, dt: float, phi: float, theta: float, p: float, q: float) -> tuple[float, float, float]:
        """(aileron, elevator, throttle) commands, normalised."""
        seg = self.segment
        self.t_seg += dt
        if self.t_seg >= seg.duration_s:
            self.i = (self.i + 1) % len(FLIGHT_SCRIPT)
            self.t_seg = 0.0
            self.roll_done = 0.0
            seg = self.segment
        if seg.roll and self.roll_done < 2 * math.pi - 0.3:
            self.roll_done += p * dt
            aileron = 1.0
        else:
            # bank error, wrapped to (-pi, pi]
            e_phi = math.atan2(math.sin(math.radians(seg.bank_deg) - phi), math.cos(math.radians(seg.bank_deg) - phi))
            aileron = float(np.clip(2.0 * e_phi - 0.5 * p, -1.0, 1.0))
        e_theta = math.radians(seg.pitch_deg) - theta
        # JSBSim: positive elevator is trailing edge down, nose down
        elevator = float(np.clip(-(3.0 * e_theta - 1.0 * q), -1.0, 1.0))
        throttle = self.throttle_trim if seg.throttle is None else seg.throttle
        return aileron, elevator, throttle


class JSBSimVehicle:
    """A JSBSim aircraft from the wheel's own data, trimmed and flown by ScriptedPilot.

    JSBSim writes an output file into its working directory even with output disabled,
    so it runs in ``workdir`` (a state or temporary directory).
    """

    PROPS = ("accelerations/a-pilot-x-ft_sec2", "accelerations/a-pilot-y-ft_sec2", "accelerations/a-pilot-z-ft_sec2",
             "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
             "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
             "position/h-sl-ft", "velocities/vc-kts", "simulation/sim-time-sec")

    def __init__(self, cfg: SourceConfig, workdir: Path) -> None:
        import jsbsim

        self.cfg = cfg
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        os.environ.setdefault("JSBSIM_DEBUG", "0")
        cwd = os.getcwd()
        os.chdir(self.workdir)
        try:
            self.fdm = jsbsim.FGFDMExec(None)
            self.fdm.set_debug_level(0)
            if not self.fdm.load_model(cfg.aircraft):
                raise ValueError(f"source.aircraft: JSBSim has no aircraft {cfg.aircraft!r}")
        finally:
            os.chdir(cwd)
        self.fdm.set_dt(1.0 / cfg.sim_hz)
        pm = self.fdm.get_property_manager()
        nodes = [pm.get_node(p, False) for p in self.PROPS]
        missing = [p for p, n in zip(self.PROPS, nodes, strict=True) if n is None]
        if missing:
            raise ValueError(f"source.aircraft {cfg.aircraft!r} has no properties {missing}")
        self.nodes = [n for n in nodes if n is not None]
        self.t_offset = 0.0
        self.resets = 0
        self._initial_conditions()

    def _initial_conditions(self) -> None:
        f = self.fdm
        f["ic/h-sl-ft"] = self.cfg.altitude_m / FT
        f["ic/vc-kts"] = self.cfg.airspeed_kt
        f["ic/psi-true-deg"] = self.cfg.heading_deg
        f["ic/gamma-deg"] = 0.0
        f.run_ic()
        f["propulsion/set-running"] = -1
        try:
            f.do_trim(1)
        except Exception as err:  # jsbsim.TrimFailureError, whose module path varies
            log.warning("JSBSim trim failed (%s); flying untrimmed", err)
        self.pilot = ScriptedPilot(float(f["fcs/throttle-cmd-norm"]))
        self.elevator_trim = float(f["fcs/elevator-cmd-norm"])

    def _read(self) -> list[float]:
        return [n.get_double_value() for n in self.nodes]

    def step(self) -> Sample:
        """Advance one sim step and return the vehicle state after it."""
        v = self._read()
        a, e, th = self.pilot.command(1.0 / self.cfg.sim_hz, v[6], v[7], v[3], v[4])
        self.fdm["fcs/aileron-cmd-norm"] = a
        self.fdm["fcs/elevator-cmd-norm"] = float(np.clip(self.elevator_trim + e, -1.0, 1.0))
        self.fdm["fcs/throttle-cmd-norm"] = th
        self.fdm.run()
        v = self._read()
        if not all(math.isfinite(x) for x in v) or v[9] * FT < 150.0 or not 35.0 < v[10] < 250.0:
            # keep flying: a crashed or stalled aircraft restarts at its initial conditions
            self.resets += 1
            log.warning("JSBSim aircraft out of its envelope (h=%.0f m, %.0f kt): reset %d",
                        v[9] * FT, v[10], self.resets)
            self.t_offset += v[11]
            self._initial_conditions()
            v = self._read()
        q = quaternion_from_euler(np.array(v[6]), np.array(v[7]), np.array(v[8]))
        return Sample(t=self.t_offset + v[11], f_B=(v[0] * FT, v[1] * FT, v[2] * FT), w_B=(v[3], v[4], v[5]),
                      q_NB=tuple(float(x) for x in q))  # type: ignore[arg-type]


def replay_samples(path: str | Path, loop: bool = True) -> Iterator[Sample]:
    """Samples of a vehicle CSV (validated), looped with time continuing across loops."""
    from .vehicle_io import read_vehicle_csv

    rec = read_vehicle_csv(path)
    period = float(rec.t[-1] - rec.t[0]) + float(np.median(np.diff(rec.t)))
    base = 0.0
    while True:
        for j in range(len(rec)):
            yield Sample(t=base + float(rec.t[j] - rec.t[0]), f_B=tuple(rec.f_B[j]), w_B=tuple(rec.w_B[j]),
                         q_NB=tuple(rec.q_NB[j]))  # type: ignore[arg-type]
        if not loop:
            return
        base += period
