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
from .mpc import MpcDesign, MpcDriver, SyncSolver, design_mpc
from .washout import (
    ATTITUDE,
    C_A,
    C_OM,
    C_OMD,
    C_P,
    C_WHEELS,
    CLASSICAL,
    INIT_RUNNING,
    N_PLAN,
    N_STATE,
    P_MODE,
    S_BLEND,
    S_FOL_FADE,
    S_INIT,
    WashoutDesign,
    design,
    follow_closed,
    follow_fade_s,
    preset_pose,
    retune,
    washout_tick,
)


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
          fz: np.ndarray, prm: np.ndarray, G: np.ndarray, pl: np.ndarray, out: np.ndarray) -> None:
    sample_segment(seg, tau, u, prm[P_MODE] == ATTITUDE)
    washout_tick(u[0:3], u[3:6], u[6:10], st, fb, fa, fz, prm, G, pl, out)


@compiled
def _ahead(seg: np.ndarray, tau: float, dt: float, n: int, u: np.ndarray, st: np.ndarray, fb: np.ndarray,
           fa: np.ndarray, fz: np.ndarray, prm: np.ndarray, G: np.ndarray, pl: np.ndarray, row: np.ndarray) -> None:
    """n ticks from tau [s] on the input segment in force, on st and fz (pass copies)."""
    for k in range(n):
        _tick(seg, tau + k * dt, u, st, fb, fa, fz, prm, G, pl, row)


@compiled
def _predict(seg: np.ndarray, tau: float, dt: float, step: int, u: np.ndarray, st: np.ndarray, fb: np.ndarray,
             fa: np.ndarray, fz: np.ndarray, prm: np.ndarray, G: np.ndarray, pl: np.ndarray, st_w: np.ndarray,
             fz_w: np.ndarray, row: np.ndarray, nodes: np.ndarray) -> None:
    """The horizon: nodes[k] = (p, v, a, Omega, Omega_dot) that the tick at
    tau + (k + 1) step dt will command if no new input comes (the ticks run ahead on the
    input segment in force, as the live ticks would), on copies of the state: ``st`` and
    ``fz`` are not touched."""
    st_w[:] = st
    fz_w[:, :] = fz
    for k in range(nodes.shape[0]):
        for j in range(step):
            _tick(seg, tau + (k * step + j + 1) * dt, u, st_w, fb, fa, fz_w, prm, G, pl, row)
        nodes[k, 0:C_A + 3 - C_P] = row[C_P:C_A + 3]
        nodes[k, C_A + 3 - C_P:] = row[C_OM:C_OMD + 3]


@compiled
def _run(segs: np.ndarray, j: int, t0: float, k0: int, dt: float, st: np.ndarray, fb: np.ndarray,
         fa: np.ndarray, fz: np.ndarray, prm: np.ndarray, G: np.ndarray, pl: np.ndarray, out: np.ndarray) -> int:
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
        _tick(segs[j], tau, u, st, fb, fa, fz, prm, G, pl, out[k, 1:])
    return j


@dataclass(frozen=True)
class PreparedConfig:
    """Everything a new config needs that takes time to build (filter design with
    python-control, 150-450 ms; the geometry), made off the control path by
    :meth:`CueingEngine.prepare` and swapped in by :meth:`CueingEngine.apply`."""

    cfg: PlatformConfig
    design: WashoutDesign
    G: np.ndarray
    mpc: MpcDesign | None = None  # the planner's QP, in the mpc mode


class CueingEngine:
    """One platform's cueing: holds the filter and limiter state between ticks.

    The filter bank has 2 N_FILTERS rows: the design in force, then (during the blend of a
    live retune) the one before it (``washout.retune``).
    """

    def __init__(self, cfg: PlatformConfig, prepared: PreparedConfig | None = None,
                 mpc_solver: object | None = None) -> None:
        p = self.prepare(cfg) if prepared is None else prepared
        self.cfg = cfg
        self.design: WashoutDesign = p.design
        self.G = p.G
        self.dt = self.design.dt
        self.n_out = C_WHEELS + self.G.shape[0]
        self.pending: PreparedConfig | None = None
        self._fade_ticks = 0  # ticks a change of mode has waited for the follow to close
        self.retunes = 0
        #: how the mpc mode's plans are solved: ``submit(design, request)``, ``take(apply_k)``
        #: (default: at once, ``mpc.SyncSolver``; a live stage passes a worker's)
        self.mpc_solver = mpc_solver
        self.mpc: MpcDriver | None = None
        self._mpc_design = p.mpc
        self.reset()

    def reset(self) -> None:
        d = self.design
        self.st = np.zeros(N_STATE)
        self.st[S_BLEND] = 1.0
        self.fb, self.fa = np.vstack([d.fb, d.fb]), np.vstack([d.fa, d.fa])
        self.fz = np.zeros((self.fb.shape[0], self.fb.shape[1] - 1))
        self.conditioner = InputConditioner(self.cfg.conditioning, self.dt)
        self._u = np.empty(10)
        self.out = np.zeros(self.n_out)
        # scratch of predict(): preallocated, nothing allocated on the control path
        self._u_w = np.empty(10)
        self._st_w, self._fz_w, self._row_w = np.empty_like(self.st), np.empty_like(self.fz), np.empty_like(self.out)
        self.pl = np.zeros(N_PLAN)
        # a fresh planner: a request made before the reset (a recovery) is never taken after it
        self.mpc = None
        self._start_mpc(self._mpc_design)

    def _start_mpc(self, d: MpcDesign | None) -> None:
        """The planner for the mpc mode (none in the others); a new one starts fallen back
        (the washout's start does so), its first plan taking over from the filters."""
        self._mpc_design = d
        if d is None:
            self.mpc = None
            return
        if self.mpc is not None and self.mpc.design is d:
            return
        k = self.mpc.k if self.mpc is not None else 0
        self.mpc = MpcDriver(d, self.mpc_solver if self.mpc_solver is not None else SyncSolver(), k=k)

    def _mpc_ahead(self, seg: np.ndarray, tau: float):
        """The planner's look ahead: n ticks from tau [s] on the segment seg, on copies."""
        def ahead(n: int, st_w: np.ndarray, fz_w: np.ndarray) -> None:
            _ahead(seg, tau, self.dt, n, self._u_w, st_w, self.fb, self.fa, fz_w, self.design.prm, self.G, self.pl,
                   self._row_w)
        return ahead

    def run_mpc(self, segs: np.ndarray, j: int, t0: float, k0: int, out: np.ndarray) -> int:
        """Batch, mpc mode: ticks k0 .. k0 + len(out) - 1 like ``_run``, the planner acting
        between compiled runs of the ticks where it has nothing to do (``MpcDriver``)."""
        m = self.mpc
        assert m is not None
        dt, k, end = self.dt, k0, k0 + out.shape[0]
        f = np.empty(10)
        while k < end:
            sample_segment(segs[j], t0 + (k - 1) * dt, f, False)  # the input of the last tick
            m.before_tick(self.st, self.pl, f[0:3])
            e = min(end, m.next_event())
            j = _run(segs, j, t0, k, dt, self.st, self.fb, self.fa, self.fz, self.design.prm, self.G, self.pl,
                     out[k - k0:e - k0])
            tau = t0 + e * dt
            m.advance_to(e, self._mpc_ahead(segs[j], tau), segs[j], tau, dt, self.st, self.fb, self.fa, self.fz)
            k = e
        return j

    @property
    def has_input(self) -> bool:
        return self.conditioner.samples > 0

    @property
    def conditioned_input(self) -> np.ndarray:
        """The input of the last tick: f_B (3) [m/s^2], w_B (3) [rad/s], q_NB (4); a copy."""
        return self._u.copy()

    @property
    def blending(self) -> bool:
        """A live retune is being blended in (``washout.retune``)."""
        return bool(self.st[S_BLEND] < 1.0)

    def push(self, t: float, f_B: np.ndarray, w_B: np.ndarray, q_NB: np.ndarray | None = None) -> None:
        """A vehicle sample at vehicle time t [s]."""
        q = np.array([1.0, 0.0, 0.0, 0.0]) if q_NB is None else q_NB
        self.conditioner.update(t, np.concatenate([f_B, w_B]), q)

    def tick(self, tau: float) -> np.ndarray:
        """Motion command row for control time tau [s] (layout ``washout.COMMAND_FIELDS``
        then wheel speeds); the returned array is reused by the next tick."""
        if self.pending is not None and self._may_swap(self.pending):
            self._swap(self.pending)
        m = self.mpc
        if m is not None:
            m.before_tick(self.st, self.pl, self._u[0:3])
        _tick(self.conditioner.segment, tau, self._u, self.st, self.fb, self.fa, self.fz, self.design.prm, self.G,
              self.pl, self.out)
        if m is not None:
            seg = self.conditioner.segment
            m.advance_to(m.k + 1, self._mpc_ahead(seg, tau + self.dt), seg, tau + self.dt, self.dt, self.st, self.fb,
                         self.fa, self.fz)
        return self.out

    def predict(self, tau: float, step: int, nodes: np.ndarray) -> None:
        """Into ``nodes`` (K, 15): what the ticks at tau + (k + 1) step dt [s] will command
        (p, v, a, Omega, Omega_dot in W) if no new vehicle state comes, tau being the time
        of the last tick; the engine's state is not changed (its ticks run ahead on copies)."""
        if self._st_w.shape != self.st.shape or self._fz_w.shape != self.fz.shape:
            self._st_w, self._fz_w = np.empty_like(self.st), np.empty_like(self.fz)
        if self._row_w.shape != self.out.shape:
            self._row_w = np.empty_like(self.out)
        _predict(self.conditioner.segment, tau, self.dt, step, self._u_w, self.st, self.fb, self.fa, self.fz,
                 self.design.prm, self.G, self.pl, self._st_w, self._fz_w, self._row_w, nodes)

    def warm_up(self) -> None:
        """Run every compiled entry point once on a scratch engine, so that nothing compiles
        (seconds, on a cold cache) in the middle of a live run."""
        from .frames import G0

        scratch = CueingEngine(self.cfg)
        for k in range(3):
            scratch.push(k * 0.01, np.array([0.0, 0.0, -G0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            scratch.tick(k * 0.01)
        scratch.predict(0.02, 2, np.empty((8, 15)))
        changed = self.cfg.model_copy(deep=True)
        changed.cueing.rotational.gain = [g * 0.5 for g in changed.cueing.rotational.gain]
        scratch.reconfigure(changed)
        scratch.tick(0.03)
        scratch.preset(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
        scratch.tick(0.04)
        # the mpc mode's planner (a live switch to it must not compile on the control path),
        # solved at once here: the scratch engine has the default solver
        m = self.cfg.model_copy(deep=True)
        m.cueing.mode = "mpc"
        scratch = CueingEngine(m)
        d = scratch.mpc
        assert d is not None
        for k in range(d.design.solve_ticks + d.design.latency_ticks + 2):
            scratch.push(k * scratch.dt, np.array([0.0, 0.0, -G0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            scratch.tick(k * scratch.dt)

    # -- live configuration: prepare off the control path, apply at a tick boundary ---------

    @staticmethod
    def prepare(cfg: PlatformConfig) -> PreparedConfig:
        """The slow part of a config change (filter design, geometry); touches no engine
        state, so a worker thread may run it while the control loop ticks."""
        return PreparedConfig(cfg, design(cfg), np.ascontiguousarray(geometry_from_config(cfg.geometry).G),
                              design_mpc(cfg) if cfg.cueing.mode == "mpc" else None)

    def apply(self, p: PreparedConfig) -> None:
        """Take a prepared config from the next tick on (microseconds: a swap of arrays).

        Filters of a changed design blend in over ``cueing.retune_blend_s`` (see
        ``washout.retune``); a config that arrives while one blends waits for it to end
        (the newest wins). A change of mode starts the new mode from the present attitude
        and gantry state; into a mode without the follow of force-turning rotations, once
        the follow has closed (``_follow_let_go``). ``rates.control_hz`` changes only with a
        restart.
        """
        if p.cfg.rates.control_hz != self.cfg.rates.control_hz:
            raise ValueError("rates.control_hz changes only with a restart")
        self.pending = p
        if self._may_swap(p):
            self._swap(p)

    def _may_swap(self, p: PreparedConfig) -> bool:
        """A pending change is taken once no blend runs and the follow lets go."""
        return not self.blending and self._follow_let_go(p)


    def _follow_let_go(self, p: PreparedConfig) -> bool:
        """A change into a mode without the follow (classical, attitude) is taken once the
        follow of a force-turning rotation has closed: until then the follow closes, slowly
        (``washout.FADE_ACCEL_SHARE``), so that the new mode starts from a sphere that no
        longer turns with the vehicle (taken at once, it stepped the commanded rate). It
        waits at most ``washout.follow_fade_s`` (what the closing takes at the design's
        limits, 3.0 s at the defaults)."""
        new_mode, mode = int(p.design.prm[P_MODE]), int(self.design.prm[P_MODE])
        if new_mode not in (CLASSICAL, ATTITUDE) or mode in (CLASSICAL, ATTITUDE) or \
                self.st[S_INIT] != INIT_RUNNING:
            return True
        if follow_closed(self.st) or self._fade_ticks * self.dt >= follow_fade_s(self.design.prm):
            return True
        self.st[S_FOL_FADE] = 1.0
        self._fade_ticks += 1
        return False

    def _swap(self, p: PreparedConfig) -> None:
        self._fade_ticks = 0
        self.st[S_FOL_FADE] = 0.0
        self.pending = None
        self.retunes += 1
        new = p.design
        if new.prm[P_MODE] != self.design.prm[P_MODE]:
            q, pos, v, a, Om = self.pose()
            self.design = new
            self.fb, self.fa = np.vstack([new.fb, new.fb]), np.vstack([new.fa, new.fa])
            if self.st[S_INIT] == INIT_RUNNING:
                preset_pose(self.st, q, pos, v, a, Om)
        else:
            self.fb, self.fa, self.fz = retune(self.fb, self.fa, self.fz, new, self.st, p.cfg.cueing.retune_blend_s)
            self.design = new
        if p.G.shape != self.G.shape:
            self.n_out = C_WHEELS + p.G.shape[0]
            self.out = np.zeros(self.n_out)
        self.G = p.G
        self.conditioner.retune(p.cfg.conditioning)
        self.cfg = p.cfg
        was = self.mpc
        self._start_mpc(p.mpc)
        if was is not None and self.mpc is not None and self.mpc is not was:
            # a retune within the mpc mode: the plan in force is followed on (its own table
            # says its steps) and the new planner's first plan takes over from its state.
            # (Through the fallback's hand-over instead, a change of a weight alone pushed
            # heave to 0.48 m/s^2, against 0.2 either way on its own.)
            self.mpc.last_plan_k = self.mpc.k

    def reconfigure(self, cfg: PlatformConfig) -> None:
        """:meth:`prepare` and :meth:`apply` in one call (offline use and tests)."""
        self.apply(self.prepare(cfg))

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


def replay_chunks(cfg: PlatformConfig, rec: VehicleRecording, chunk: int = CHUNK_TICKS,
                  prepared: PreparedConfig | None = None) -> Iterator[np.ndarray]:
    """Batch: a whole recording to motion commands at the control rate, in chunks.

    Yields arrays (<= chunk, 1 + 19 + n): t [s], then the command row of
    :meth:`CueingEngine.tick`. The array is reused: copy it to keep it. Memory stays
    bounded however long the recording. ``prepared``: ``CueingEngine.prepare(cfg)``, made
    once for many recordings (the filter design takes 150-450 ms).
    """
    eng = CueingEngine(cfg, prepared)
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
        if eng.mpc is None:
            j = _run(segs, j, float(rec.t[0]), k0, eng.dt, eng.st, eng.fb, eng.fa, eng.fz, d.prm, eng.G, eng.pl, view)
        else:
            j = eng.run_mpc(segs, j, float(rec.t[0]), k0, view)
        yield view


def replay(cfg: PlatformConfig, rec: VehicleRecording, prepared: PreparedConfig | None = None) -> np.ndarray:
    """Batch replay of a whole recording into one array (see :func:`replay_chunks`)."""
    return np.concatenate([c.copy() for c in replay_chunks(cfg, rec, prepared=prepared)])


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
