"""The cueing engine: conditioning + washout + exact kinematics, streaming or batch.

Streaming (a live stage): :meth:`CueingEngine.push` a vehicle sample whenever one arrives,
:meth:`CueingEngine.tick` once per control period. Batch (replay of a recording):
:func:`replay`. Both run the same compiled tick and agree to 1e-9.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .conditioning import SEG_T, InputConditioner, condition_all, noise_vectors, sample_segment
from .config import PlatformConfig
from .jit import compiled
from .kinematics import geometry_from_config
from .washout import ATTITUDE, C_WHEELS, N_STATE, P_MODE, WashoutDesign, design, preset_pose, retune, washout_tick


@dataclass
class VehicleRecording:
    """Vehicle motion samples (irregular times allowed).

    t: (m,) [s] strictly increasing; f_B: (m, 3) specific force [m/s^2] in body axes
    (x fwd, y right, z down; level flight f_z = -9.80665); w_B: (m, 3) body rates [rad/s];
    q_NB: (m, 4) attitude, scalar first (identity where not given).
    """

    t: np.ndarray
    f_B: np.ndarray
    w_B: np.ndarray
    q_NB: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


@compiled
def _tick(seg: np.ndarray, tau: float, u: np.ndarray, st: np.ndarray, fb: np.ndarray, fa: np.ndarray,
          fz: np.ndarray, prm: np.ndarray, G: np.ndarray, out: np.ndarray) -> None:
    sample_segment(seg, tau, u, prm[P_MODE] == ATTITUDE)
    washout_tick(u[0:3], u[3:6], u[6:10], st, fb, fa, fz, prm, G, out)


@compiled
def _run(segs: np.ndarray, j: int, t0: float, k0: int, dt: float, st: np.ndarray, fb: np.ndarray,
         fa: np.ndarray, fz: np.ndarray, prm: np.ndarray, G: np.ndarray, out: np.ndarray) -> int:
    """Ticks k0 .. k0 + len(out) - 1 at tau = t0 + k dt into ``out`` (t, command row).

    j: index of the segment in force; returns the index in force after the last tick.
    """
    u = np.empty(10)
    m = segs.shape[0]
    for k in range(out.shape[0]):
        tau = t0 + (k0 + k) * dt
        while j + 1 < m and segs[j + 1, SEG_T] <= tau + 1e-12:
            j += 1
        out[k, 0] = tau
        _tick(segs[j], tau, u, st, fb, fa, fz, prm, G, out[k, 1:])
    return j


class CueingEngine:
    """One platform's cueing: holds the filter and limiter state between ticks."""

    def __init__(self, cfg: PlatformConfig) -> None:
        self.cfg = cfg
        self.geometry = geometry_from_config(cfg.geometry)
        self.G = np.ascontiguousarray(self.geometry.G)
        self.design: WashoutDesign = design(cfg)
        self.dt = self.design.dt
        self.n_out = C_WHEELS + self.geometry.n
        self.reset()

    def reset(self) -> None:
        self.st = np.zeros(N_STATE)
        self.fz = np.zeros((self.design.fb.shape[0], self.design.fb.shape[1] - 1))
        self.conditioner = InputConditioner(self.cfg.conditioning, self.dt)
        self._u = np.empty(10)
        self.out = np.zeros(self.n_out)

    @property
    def has_input(self) -> bool:
        return self.conditioner.samples > 0

    def push(self, t: float, f_B: np.ndarray, w_B: np.ndarray, q_NB: np.ndarray | None = None) -> None:
        """A vehicle sample at vehicle time t [s]."""
        q = np.array([1.0, 0.0, 0.0, 0.0]) if q_NB is None else q_NB
        self.conditioner.update(t, np.concatenate([f_B, w_B]), q)

    def tick(self, tau: float) -> np.ndarray:
        """Motion command row for control time tau [s] (layout ``washout.COMMAND_FIELDS``
        then wheel speeds); the returned array is reused by the next tick."""
        d = self.design
        _tick(self.conditioner.segment, tau, self._u, self.st, d.fb, d.fa, self.fz, d.prm, self.G, self.out)
        return self.out

    def warm_up(self) -> None:
        """Run every compiled entry point once on a scratch engine, so that nothing compiles
        (seconds, on a cold cache) in the middle of a live run."""
        from .frames import G0

        scratch = CueingEngine(self.cfg)
        for k in range(3):
            scratch.push(k * 0.01, np.array([0.0, 0.0, -G0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            scratch.tick(k * 0.01)
        scratch.reconfigure(self.cfg)
        scratch.preset(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
        scratch.tick(0.03)

    def reconfigure(self, cfg: PlatformConfig) -> None:
        """Take a new config live, without a jump: filters retuned bumplessly, pose and
        gantry state kept (the workspace manager carries the gantry onto the new desired
        motion within its limits), new geometry from the next tick. ``rates`` must not
        change (a new control rate needs a restart)."""
        if cfg.rates.control_hz != self.cfg.rates.control_hz:
            raise ValueError("rates.control_hz changes only with a restart")
        new = design(cfg)
        self.fz = retune(self.design.fb, self.fz, new, self.st)
        self.design = new
        self.geometry = geometry_from_config(cfg.geometry)
        G = np.ascontiguousarray(self.geometry.G)
        if G.shape != self.G.shape:
            self.n_out = C_WHEELS + self.geometry.n
            self.out = np.zeros(self.n_out)
        self.G = G
        self.conditioner.retune(cfg.conditioning)
        self.cfg = cfg

    def preset(self, q_WC, p, v, a, Omega) -> None:
        """Pick the platform up where it is (after a restart): the next tick starts from
        this cockpit attitude, gantry state [m, m/s, m/s^2] and sphere rate [rad/s] in W."""
        preset_pose(self.st, q_WC, p, v, a, Omega)

    def pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q_WC, p, v, a, Omega) after the last tick."""
        from .washout import S_A, S_OM, S_P, S_Q, S_V

        st = self.st
        return (st[S_Q:S_Q + 4].copy(), st[S_P:S_P + 3].copy(), st[S_V:S_V + 3].copy(), st[S_A:S_A + 3].copy(),
                st[S_OM:S_OM + 3].copy())

    @property
    def clamp_count(self) -> int:
        """How often the last-resort position clamp acted (must stay 0)."""
        from .washout import S_CLAMPS

        return int(self.st[S_CLAMPS])


def warm_compiled_code(cfg: PlatformConfig) -> None:
    """Compile (or load from the cache) every compiled entry point the stages use, once,
    before they start: several processes compiling at once on a cold cache take long."""
    from .safety import Limits, PlatformState

    CueingEngine(cfg).warm_up()
    lim, s = Limits(cfg), PlatformState.home()
    lim.follow(s, np.zeros(3), np.zeros(3), np.zeros(3))
    lim.brake(s)


def control_ticks(t_first: float, t_last: float, dt: float) -> int:
    return int(np.floor((t_last - t_first) / dt + 1e-9)) + 1


#: Ticks per chunk of a batch replay: ~12 MB of output for three wheels, reused.
CHUNK_TICKS = 1 << 16


def replay_chunks(cfg: PlatformConfig, rec: VehicleRecording, chunk: int = CHUNK_TICKS) -> Iterator[np.ndarray]:
    """Batch: a whole recording to motion commands at the control rate, in chunks.

    Yields arrays (<= chunk, 1 + 19 + n): t [s], then the command row of
    :meth:`CueingEngine.tick`. The array is reused: copy it to keep it. Memory stays
    bounded however long the recording.
    """
    eng = CueingEngine(cfg)
    q, r = noise_vectors(cfg.conditioning)
    z = np.ascontiguousarray(np.column_stack([rec.f_B, rec.w_B]))
    segs = condition_all(np.ascontiguousarray(rec.t, dtype=float), z, np.ascontiguousarray(rec.q_NB), q, r,
                         eng.dt, cfg.conditioning.max_extrapolation_s)
    n = control_ticks(float(rec.t[0]), float(rec.t[-1]), eng.dt)
    d = eng.design
    buf = np.empty((min(chunk, n), 1 + eng.n_out))
    j = 0
    for k0 in range(0, n, chunk):
        view = buf[: min(chunk, n - k0)]
        j = _run(segs, j, float(rec.t[0]), k0, eng.dt, eng.st, d.fb, d.fa, eng.fz, d.prm, eng.G, view)
        yield view


def replay(cfg: PlatformConfig, rec: VehicleRecording) -> np.ndarray:
    """Batch replay of a whole recording into one array (see :func:`replay_chunks`)."""
    return np.concatenate([c.copy() for c in replay_chunks(cfg, rec)])


def stream(cfg: PlatformConfig, rec: VehicleRecording, pushed_by_tick: np.ndarray | None = None,
           n_ticks: int | None = None) -> np.ndarray:
    """The streaming path over a recording, for tests and for comparison with :func:`replay`.

    By default sample j is pushed once control time reaches it (as :func:`replay` does).
    ``pushed_by_tick[k]``, if given, is how many samples had arrived before tick k (as a
    live stage records it), which reproduces a live run exactly.
    """
    eng = CueingEngine(cfg)
    t0 = float(rec.t[0])
    n = n_ticks if n_ticks is not None else control_ticks(t0, float(rec.t[-1]), eng.dt)
    out = np.empty((n, 1 + eng.n_out))
    j = 0
    for k in range(n):
        tau = t0 + k * eng.dt
        due = int(pushed_by_tick[k]) if pushed_by_tick is not None else None
        while j < len(rec) and (rec.t[j] <= tau + 1e-12 if due is None else j < due):
            eng.push(float(rec.t[j]), rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        out[k, 0] = tau
        out[k, 1:] = eng.tick(tau)
    return out
