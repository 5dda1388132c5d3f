"""Model-predictive cueing (``cueing.mode: mpc``): the gantry and the tilt planned as a QP.

What is planned. The unlimited mode's rotational onsets (the high-passed body rates that
tilt gravity) and its yaw about the vertical (followed 1:1) stay as they are; the planner
takes over what the filters did with the rest: the gantry (three axes of W) and the tilt
coordination (two tilt rates about W's horizontal axes). Every ``cueing.mpc.solve_every_s``
it solves, over N = ``steps`` steps of T = ``step_s``, for the gantry's jerk per axis and the
tilt's angular acceleration per horizontal axis, each held over a step, that minimise what
the pilot would perceive wrongly, inside the gantry's limits and the tilt's rate limit.

The model (per axis of W, linear; frames: ``atlas_cueing.frames``). The cockpit's specific
force minus the vehicle's, in W, is e_W = (a_W - g_W) - R_WC f_B. Over the horizon the
attitude is the nominal one R_nom (the onsets and the yaw run ahead on the vehicle input
in force, the tilt rates held) turned by the small tilt theta that the plan adds: R_WC ~
(I + [theta x]) R_nom. With f_nom = R_nom f_B ~ (., ., -G0),
    e_x = a_x + G0 tau_x - r_x,   e_y = a_y + G0 tau_y - r_y,   e_z = a_z - r_z,
    r = R_nom f_B + g_W,   tau_x = theta_y,   tau_y = -theta_x,
so each axis is a chain of its own: gantry p' = v, v' = a, a' = j; tilt tau' = om - om0,
om' = alpha (om: the tilt rate, om0 its value at the start, held by the nominal attitude);
otolith on e (2 states), canal on the tilt rate om (3 states, horizontal axes). The cost
sums, at every node, w_f (otolith out)^2 + w_r (canal out)^2 + w_p p^2 + w_v v^2 (the last
two times ``weights.terminal`` at the end) and, per step, w_j j^2 + w_alpha alpha^2;
constraints: |p|, |v|, |a|, |j| within ``limit_fraction`` of the gantry's limits, |om| within
the tilt rate limit per axis, |alpha| within ``tilt_acceleration_limit_deg_s2``. Exact
discretisation for inputs held over a step; the problem is condensed (the inputs are the
only unknowns) and solved by OSQP, warm-started from the last plan.

Why OSQP (not CasADi): the problem is a convex QP whose matrices are fixed by the config;
only the linear cost and the bounds change between solves. OSQP takes exactly that
(``update(q, l, u)``), warm-starts, needs no code generation or compiler, releases the
GIL while it solves (the control thread ticks on beside a solve in a worker), and ships as
one small wheel. A nonlinear model (CasADi + IPOPT) would buy little here: the small-tilt
model is refreshed from the true attitude 50 times a second, and beyond ``max_tilt_deg``
the filters take over.

Timing. A plan made from the state at tick k (predicted to tick k + L, L = ``latency_s``, by
running the ticks ahead on copies) is followed from tick k + L; one not ready by then is
dropped (``late``). No plan taken for ``max_plan_age_s``: the unlimited filters take over.
The gantry's desired motion becomes the filters' plus the gap from them to where the plan
left it, a gap that closes smoothly (three poles at -1 / ``fallback_decay_s``: continuous
in position, velocity and acceleration); the tilt rate blends from the plan's (held) into
the filters' tilt law over ``fallback_blend_s``. Once that blend is done, the next plan
takes over at once from where the gantry and the tilt are (a plan starts from that state:
continuous again). In the batch replay and
the tests a plan is solved at once (:class:`SyncSolver`); a live stage solves in a worker.
"""

from __future__ import annotations

import collections
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .conditioning import sample_segment
from .config import PlatformConfig
from .filters import tdf2_step, zoh
from .frames import G0, qexp, qmul, qnormalize, qrotate, qrotate_inv
from .jit import compiled_nogil
from .washout import (
    F_RATE,
    L_STEP_TICKS,
    L_STEPS,
    L_U,
    PLAN_INPUTS,
    S_A,
    S_CANAL,
    S_MPC_A,
    S_MPC_FB,
    S_MPC_FB_ON,
    S_MPC_GAP_SET,
    S_MPC_K,
    S_MPC_OM,
    S_MPC_P,
    S_MPC_V,
    S_OTO,
    S_Q,
    UP_C,
    vestibular_models,
)

#: Horizontal axes: p v a tau om-om0 | otolith (2) | canal (3); vertical: p v a | otolith (2)
NX_H, NX_V = 10, 5
NU_H, NU_V = 2, 1
#: The QP's bounds lie this fraction inside the planned limits (``limit_fraction``), so that a
#: solution within OSQP's tolerance still keeps them
BOUND_MARGIN = 0.01
#: OSQP's iteration cap (~5 ms here, within ``latency_s``): the iterate then is taken if it
#: keeps every bound (``MpcSolver.solve``), else the last plan is followed on
MAX_ITER = 400


@dataclass(frozen=True)
class AxisModel:
    """One axis's model over a step: x+ = Ad x + Bd u + Ed d (inputs held over the step)."""

    Ad: np.ndarray
    Bd: np.ndarray
    Ed: np.ndarray

    @property
    def nx(self) -> int:
        return self.Ad.shape[0]

    @property
    def nu(self) -> int:
        return self.Bd.shape[1]


def axis_models(cfg: PlatformConfig) -> tuple[AxisModel, AxisModel]:
    """The horizontal and vertical axis models of ``cfg.cueing.mpc`` (module doc)."""
    m = cfg.cueing.mpc
    (Ao, Bo, _), (Ac, Bc, _) = vestibular_models(cfg)
    # horizontal: x = [p, v, a, tau, om - om0, xo (2), xc (3)], u = [j, alpha], d = [r, om0]
    A = np.zeros((NX_H, NX_H))
    B = np.zeros((NX_H, NU_H))
    E = np.zeros((NX_H, 2))
    A[0, 1] = A[1, 2] = A[3, 4] = 1.0
    B[2, 0] = B[4, 1] = 1.0
    A[5:7, 5:7] = Ao
    A[5:7, 2] = Bo          # otolith input a + G0 tau - r
    A[5:7, 3] = G0 * Bo
    E[5:7, 0] = -Bo
    A[7:10, 7:10] = Ac
    A[7:10, 4] = Bc         # canal input om = om0 + (om - om0)
    E[7:10, 1] = Bc
    Ad, BE = zoh(A, np.hstack([B, E]), m.step_s)
    horizontal = AxisModel(Ad, BE[:, :NU_H], BE[:, NU_H:])
    # vertical: x = [p, v, a, xo (2)], u = [j], d = [r_z]
    A = np.zeros((NX_V, NX_V))
    B = np.zeros((NX_V, NU_V))
    E = np.zeros((NX_V, 1))
    A[0, 1] = A[1, 2] = 1.0
    B[2, 0] = 1.0
    A[3:5, 3:5] = Ao
    A[3:5, 2] = Bo
    E[3:5, 0] = -Bo
    Ad, BE = zoh(A, np.hstack([B, E]), m.step_s)
    vertical = AxisModel(Ad, BE[:, :NU_V], BE[:, NU_V:])
    return horizontal, vertical


def position_weight(cfg: PlatformConfig, axis: int) -> float:
    """weights.position per axis [1/m^2], for the position as a fraction of the stroke:
    w (p / P)^2 (heave's half stroke weighs four times)."""
    return cfg.cueing.mpc.weights.position / cfg.gantry.limits.position_m[axis] ** 2


def velocity_weight(cfg: PlatformConfig, axis: int) -> float:
    return cfg.cueing.mpc.weights.velocity / cfg.gantry.limits.velocity_m_s[axis] ** 2


def terminal_cost(cfg: PlatformConfig, axis: int) -> np.ndarray:
    """The cost to go beyond the horizon of a gantry axis's state (p, v, a, otolith 2): the
    Riccati solution P of the unconstrained infinite-horizon problem of bringing the gantry
    home, its acceleration perceived through the otolith (e = a),
        P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q,
    at the horizon's step. Without it a horizon of a second or two does not see that a
    gantry sent off at speed has to be stopped, felt, and brought back (the closed loop
    swings from end to end of the stroke)."""
    from scipy.linalg import solve_discrete_are

    m = cfg.cueing.mpc
    w = m.weights
    (Ao, Bo, Co), _ = vestibular_models(cfg)
    A = np.zeros((5, 5))
    A[0, 1] = A[1, 2] = 1.0
    A[3:5, 3:5] = Ao
    A[3:5, 2] = Bo
    B = np.zeros((5, 1))
    B[2, 0] = 1.0
    Ad, Bd = zoh(A, B, m.step_s)
    Q = np.zeros((5, 5))
    Q[0, 0], Q[1, 1] = max(position_weight(cfg, axis), 1e-6), velocity_weight(cfg, axis)
    Q[2, 2] = 1e-6  # keeps (A, Q) detectable whatever the weights
    Q[3:5, 3:5] = w.specific_force * np.outer(Co, Co)
    P = solve_discrete_are(Ad, Bd, Q, np.array([[w.jerk * m.step_s]]))
    return 0.5 * (P + P.T)


def condense(md: AxisModel, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prediction over N steps, X = Sx x0 + Su U + Sd D (X = [x_1 .. x_N], U and D the
    inputs and demands of steps 0 .. N-1): x_k = Ad^k x0 + sum_i<k Ad^(k-1-i) (Bd u_i + Ed d_i)."""
    nx, nu, nd = md.nx, md.nu, md.Ed.shape[1]
    powers = [np.eye(nx)]
    for _ in range(N):
        powers.append(md.Ad @ powers[-1])
    Sx = np.vstack(powers[1:])
    Su = np.zeros((N * nx, N * nu))
    Sd = np.zeros((N * nx, N * nd))
    for k in range(N):
        for i in range(k + 1):
            Su[k * nx:(k + 1) * nx, i * nu:(i + 1) * nu] = powers[k - i] @ md.Bd
            Sd[k * nx:(k + 1) * nx, i * nd:(i + 1) * nd] = powers[k - i] @ md.Ed
    return Sx, Su, Sd


@dataclass(frozen=True)
class MpcDesign:
    """What one config's planner needs, built off the control path (``prepare``).

    The QP is condensed: its unknowns are the inputs alone, scaled to unit curvature of the
    cost (U = S U'); per axis, the cost's linear term is q = Fq [x0, D] and the state-bound
    rows are offset by Fc [x0, D]; every constraint row is scaled by its bound. (A sparse
    form, states as unknowns too, took 2-3 times as long per iteration here.)"""

    N: int
    step_ticks: int
    solve_ticks: int
    latency_ticks: int
    max_age_ticks: int
    max_tilt_rad: float
    models: tuple[AxisModel, AxisModel, AxisModel]  # x, y, z
    P: sp.csc_matrix       # the QP's Hessian (upper triangle), in U'
    A: sp.csc_matrix       # per axis: its state bounds, then its input boxes (rows scaled)
    Fq: tuple[np.ndarray, ...]
    Fc: tuple[np.ndarray, ...]
    lo: np.ndarray         # the bounds (unscaled), before the free response's offset
    hi: np.ndarray
    u_slices: tuple[slice, ...]
    c_slices: tuple[slice, ...]   # per axis: its state-bound rows
    om_rows: tuple[np.ndarray, ...]  # per horizontal axis: the rows of its tilt-rate bound
    bounds: tuple[np.ndarray, ...]   # per axis: |p|, |v|, |a| (|om|) as planned (margin off)
    Gc: tuple[np.ndarray, ...]       # per axis: the state-bound rows' response to U (unscaled)
    limits: np.ndarray     # (5,): |j_x|, |j_y|, |j_z|, |alpha| bounds, as planned
    vestibular: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # Ao, Bo, Ac, Bc (continuous)
    scale: np.ndarray      # U = scale * U'
    row_scale: np.ndarray  # the QP's rows are the bounds' rows times this
    n_u: int


def design_mpc(cfg: PlatformConfig) -> MpcDesign:
    """The planner's QP for ``cfg`` (matrices fixed by the config; module doc)."""
    m, lim = cfg.cueing.mpc, cfg.gantry.limits
    hz = cfg.rates.control_hz
    N = m.steps
    hor, ver = axis_models(cfg)
    w = m.weights
    c = m.limit_fraction
    # each horizontal tilt rate within R / sqrt(2), so that the rate of the tilt as a whole,
    # |(om_x, om_y)|, stays within the tilt rate limit R, as the unlimited mode's does (a box of
    # R per axis let a diagonal demand tilt at 1.4 R, above the canal threshold for seconds)
    R_tilt = math.radians(cfg.cueing.tilt.rate_limit_deg_s) / math.sqrt(2.0)
    alpha_max = math.radians(m.tilt_acceleration_limit_deg_s2)
    (Ao, Bo, Co), (Ac, Bc, Cc) = vestibular_models(cfg)

    def ticks(t: float) -> int:
        return max(1, round(t * hz))

    # the cost to go of the gantry's (p, v, a) alone: the otolith's state at the end also
    # holds errors no motion removes (a sustained |f| != g on heave), and weighting it there
    # would hold the gantry off home to offset them
    blocks_P, blocks_A, Fq, Fc, lo, hi, u_sl, c_sl, om_rows, bounds = [], [], [], [], [], [], [], [], [], []
    G_rows: list[np.ndarray] = []
    u0 = c0 = 0
    for axis in range(3):
        md = hor if axis < 2 else ver
        nx, nu = md.nx, md.nu
        Sx, Su, Sd = condense(md, N)
        P_end = w.terminal * terminal_cost(cfg, axis)[:3, :3]
        o = 5 if axis < 2 else 3  # the otolith's states
        q = np.zeros((nx, nx))
        q[0, 0], q[1, 1] = position_weight(cfg, axis), velocity_weight(cfg, axis)
        q[o:o + 2, o:o + 2] = w.specific_force * np.outer(Co, Co)
        if axis < 2:
            q[7:10, 7:10] = w.rotation * np.outer(Cc, Cc)
        Q = np.kron(np.eye(N), q)
        Q[(N - 1) * nx:(N - 1) * nx + 3, (N - 1) * nx:(N - 1) * nx + 3] += P_end
        H = Su.T @ Q @ Su + np.diag(np.tile([w.jerk, w.tilt_acceleration][:nu], N))
        blocks_P.append(0.5 * (H + H.T))
        Fq.append(Su.T @ Q @ np.hstack([Sx, Sd]))  # q = Su^T Q (Sx x0 + Sd D)
        rows = [0, 1, 2] + ([4] if axis < 2 else [])  # p, v, a (and om - om0) at every node
        sel = np.zeros((N * len(rows), N * nx))
        for k in range(N):
            for r_i, r in enumerate(rows):
                sel[k * len(rows) + r_i, k * nx + r] = 1.0
        Fc.append(sel @ np.hstack([Sx, Sd]))
        G_rows.append(sel @ Su)
        b = np.array([c * lim.position_m[axis], c * lim.velocity_m_s[axis], c * lim.acceleration_m_s2[axis]]
                     + ([R_tilt] if axis < 2 else []))
        ub = np.array([c * lim.jerk_m_s3[axis], alpha_max][:nu])
        bounds.append(b)
        bq, ubq = (1.0 - BOUND_MARGIN) * b, (1.0 - BOUND_MARGIN) * ub
        blocks_A.append(np.vstack([sel @ Su, np.eye(N * nu)]))
        lo.append(np.concatenate([-np.tile(bq, N), -np.tile(ubq, N)]))
        hi.append(np.concatenate([np.tile(bq, N), np.tile(ubq, N)]))
        nb = N * len(rows)
        u_sl.append(slice(u0, u0 + N * nu))
        c_sl.append(slice(c0, c0 + nb))
        if axis < 2:
            om_rows.append(np.arange(c0 + 3, c0 + nb, len(rows)))
        u0 += N * nu
        c0 += nb + N * nu
    # the unknowns scaled to unit curvature of the cost, U = S U' with S = diag(H)^-1/2
    # (jerks of tens of m/s^3 beside tilt accelerations of tenths of rad/s^2), each row
    # scaled by its bound
    S = np.concatenate([1.0 / np.sqrt(np.diag(b)) for b in blocks_P])
    Sm = sp.diags(S)
    P = sp.triu(Sm @ sp.block_diag(blocks_P, format="csc") @ Sm, format="csc")
    hi_all = np.concatenate(hi)
    rs = 1.0 / hi_all
    A = (sp.diags(rs) @ sp.block_diag(blocks_A, format="csc") @ Sm).tocsc()
    Fq = [S[u_sl[a]][:, None] * Fq[a] for a in range(3)]
    return MpcDesign(
        N=N, step_ticks=ticks(m.step_s), solve_ticks=ticks(m.solve_every_s),
        latency_ticks=min(ticks(m.latency_s), ticks(m.solve_every_s) - 1) if ticks(m.solve_every_s) > 1 else 0,
        max_age_ticks=ticks(m.max_plan_age_s),
        max_tilt_rad=math.radians(m.max_tilt_deg), models=(hor, hor, ver), P=P, A=A, Fq=tuple(Fq), Fc=tuple(Fc),
        lo=np.concatenate(lo), hi=hi_all, u_slices=tuple(u_sl), c_slices=tuple(c_sl), om_rows=tuple(om_rows),
        bounds=tuple(bounds), Gc=tuple(G_rows),
        limits=np.array([c * lim.jerk_m_s3[0], c * lim.jerk_m_s3[1], c * lim.jerk_m_s3[2], alpha_max, alpha_max]),
        vestibular=(Ao, Bo, Ac, Bc), scale=S, row_scale=rs, n_u=u0)


@dataclass
class PlanRequest:
    """What a plan is made from: copies of the engine's state at the tick it will be
    followed from (``st``, ``fz``), the input segment in force and the filter bank.
    :meth:`complete` (the solver's thread) runs the nominal ahead and sets x0, om0, r."""

    apply_k: int
    driver: int         # the serial of the driver (one per design) that made it
    st: np.ndarray
    fz: np.ndarray
    seg: np.ndarray
    fb: np.ndarray
    fa: np.ndarray
    tau: float          # time of tick apply_k [s]
    dt: float
    step_ticks: int
    N: int
    Ao: np.ndarray  # the vestibular models (continuous), for a return's settled start
    Bo: np.ndarray
    Ac: np.ndarray
    Bc: np.ndarray
    x0: tuple[np.ndarray, ...] = ()  # per axis x, y, z (module doc)
    om0: np.ndarray = field(default_factory=lambda: np.zeros(2))  # tilt rates the nominal holds
    r: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) r = R_nom f_B + g_W

    def complete(self) -> None:
        if self.x0:
            return
        st = self.st
        if st[S_MPC_FB_ON] > 0.5:  # a return from the filters: from the present error on
            f = np.empty(10)
            sample_segment(self.seg, self.tau, f, False)
            settle_perception(st, self.Ao, self.Bo, self.Ac, self.Bc, f[0:3])
        r = np.empty((self.N, 3))
        _nominal(self.seg, self.tau, self.dt, np.empty(10), st, self.fb, self.fa, self.fz, self.step_ticks, r)
        self.r = r
        self.om0 = st[S_MPC_OM:S_MPC_OM + 2].copy()
        hor = [np.concatenate([[st[S_MPC_P + i], st[S_MPC_V + i], st[S_MPC_A + i], 0.0, 0.0],
                               st[S_OTO + 2 * i:S_OTO + 2 * i + 2], st[S_CANAL + 3 * i:S_CANAL + 3 * i + 3]])
               for i in range(2)]
        ver = np.concatenate([[st[S_MPC_P + 2], st[S_MPC_V + 2], st[S_MPC_A + 2]], st[S_OTO + 4:S_OTO + 6]])
        self.x0 = (hor[0], hor[1], ver)


@dataclass
class PlanResult:
    apply_k: int
    table: np.ndarray | None  # (N, 5): j_x, j_y, j_z, alpha_x, alpha_y; None: no plan
    status: str
    solve_s: float
    iterations: int = 0
    driver: int = -1


class MpcSolver:
    """One OSQP problem for one design, warm-started from solve to solve. Not thread-safe:
    one solve at a time (a live stage runs it in one worker)."""

    def __init__(self, d: MpcDesign) -> None:
        import osqp

        self.d = d
        self.prob = osqp.OSQP()
        self.prob.setup(d.P, np.zeros(d.n_u), d.A, d.lo * d.row_scale, d.hi * d.row_scale, verbose=False,
                        eps_abs=1e-4, eps_rel=1e-4, max_iter=MAX_ITER, polishing=False, warm_starting=True,
                        adaptive_rho=True)

    @staticmethod
    def demand(req: PlanRequest, axis: int) -> np.ndarray:
        """d_k of the axis over the horizon (N, nd): horizontal (r_k, om0), vertical (r_k)."""
        if axis < 2:
            return np.column_stack([req.r[:, axis], np.full(req.r.shape[0], req.om0[axis])])
        return req.r[:, 2:3]

    def vectors(self, req: PlanRequest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The QP's q, l, u for a request (module doc)."""
        d = self.d
        q = np.empty(d.n_u)
        lo, hi = d.lo.copy(), d.hi.copy()
        for axis in range(3):
            z = np.concatenate([req.x0[axis], self.demand(req, axis).ravel()])
            q[d.u_slices[axis]] = d.Fq[axis] @ z
            rows = d.c_slices[axis]
            off = d.Fc[axis] @ z
            lo[rows] -= off
            hi[rows] -= off
            if axis < 2:  # |om0 + (om - om0)| <= R: the bound is on om, the state on om - om0
                lo[d.om_rows[axis]] -= req.om0[axis]
                hi[d.om_rows[axis]] -= req.om0[axis]
        return q, lo * d.row_scale, hi * d.row_scale

    def solve(self, req: PlanRequest) -> PlanResult:
        res = self._solve(req)
        res.driver = req.driver
        return res

    def _solve(self, req: PlanRequest) -> PlanResult:
        """A plan, or none (``table`` None) with the reason in ``status``. A solution is
        taken when its inputs, rolled out through the model on their own, keep every bound
        (the QP's lie ``BOUND_MARGIN`` inside): then also one that OSQP left inexact or at
        its iteration cap, which happens when a demand far beyond the stroke meets the
        bounds for most of the horizon (it is feasible; optimal only nearly)."""
        d = self.d
        req.complete()
        q, lo, hi = self.vectors(req)
        if not (np.isfinite(q).all() and np.isfinite(lo).all() and np.isfinite(hi).all()):
            return PlanResult(req.apply_k, None, "non-finite request", 0.0)
        self.prob.update(q=q, l=lo, u=hi)
        res = self.prob.solve(raise_error=False)
        t, it, status = float(res.info.run_time), int(res.info.iter), str(res.info.status)
        if status not in ("solved", "solved inaccurate", "maximum iterations reached") or res.x is None \
                or not np.isfinite(res.x).all():
            return PlanResult(req.apply_k, None, status, t, it)
        x = res.x * d.scale
        table = np.empty((d.N, PLAN_INPUTS))
        hx, hy, vz = (x[s] for s in d.u_slices)
        table[:, 0], table[:, 3] = hx[0::2], hx[1::2]
        table[:, 1], table[:, 4] = hy[0::2], hy[1::2]
        table[:, 2] = vz
        if (np.abs(table) > d.limits * (1.0 + 1e-3) + 1e-9).any():
            return PlanResult(req.apply_k, None, f"{status}: an input beyond its bound", t, it)
        np.clip(table, -d.limits, d.limits, out=table)
        for axis in range(3):
            u = np.column_stack([table[:, axis], table[:, 3 + axis]]) if axis < 2 else table[:, 2:3]
            z = np.concatenate([req.x0[axis], self.demand(req, axis).ravel()])
            y = d.Fc[axis] @ z + d.Gc[axis] @ u.ravel()
            if axis < 2:
                y[3::4] += req.om0[axis]  # om = om0 + (om - om0)
            if (np.abs(y) > np.tile(d.bounds[axis], d.N) * (1.0 + 1e-3) + 1e-9).any():
                return PlanResult(req.apply_k, None, f"{status}: a bound not kept", t, it)
        return PlanResult(req.apply_k, table, status, t, it)


class SyncSolver:
    """Solves each request at once (batch replay, tests): never late."""

    def __init__(self) -> None:
        self._result: PlanResult | None = None
        self._solver: MpcSolver | None = None

    def submit(self, d: MpcDesign, req: PlanRequest) -> None:
        if self._solver is None or self._solver.d is not d:
            self._solver = MpcSolver(d)
        self._result = self._solver.solve(req)

    def take(self, apply_k: int) -> PlanResult | None:
        r, self._result = self._result, None
        return r if r is not None and r.apply_k == apply_k else None


@compiled_nogil
def _nominal(seg: np.ndarray, tau: float, dt: float, u: np.ndarray, st: np.ndarray, fb: np.ndarray,
             fa: np.ndarray, fz: np.ndarray, step_ticks: int, r: np.ndarray) -> None:
    """r[k] = R_nom f_B + g_W at the middle of step k (module doc): from the state ``st``
    (copies; a tick's start), the unlimited mode's onsets and yaw run ahead on the input
    segment in force, the tilt rates held at st's; fz is changed (pass a copy)."""
    q = (st[S_Q], st[S_Q + 1], st[S_Q + 2], st[S_Q + 3])
    om_W = (-st[S_MPC_OM + 1], st[S_MPC_OM], 0.0)
    n = r.shape[0]
    mid = step_ticks // 2
    for k in range(n * step_ticks):
        sample_segment(seg, tau + k * dt, u, False)
        d = qrotate_inv(q, UP_C)
        wd = u[3] * d[0] + u[4] * d[1] + u[5] * d[2]
        tp = qrotate_inv(q, om_W)
        w0 = wd * d[0] + tp[0] + tdf2_step(fb, fa, fz, F_RATE, u[3] - wd * d[0])
        w1 = wd * d[1] + tp[1] + tdf2_step(fb, fa, fz, F_RATE + 1, u[4] - wd * d[1])
        w2 = wd * d[2] + tp[2] + tdf2_step(fb, fa, fz, F_RATE + 2, u[5] - wd * d[2])
        q = qnormalize(qmul(q, qexp((w0 * dt, w1 * dt, w2 * dt))))
        if k % step_ticks == mid:
            fW = qrotate(q, (u[0], u[1], u[2]))
            s = k // step_ticks
            r[s, 0], r[s, 1], r[s, 2] = fW[0], fW[1], fW[2] + G0


def settle_perception(st: np.ndarray, Ao: np.ndarray, Bo: np.ndarray, Ac: np.ndarray, Bc: np.ndarray,
                      f_B: np.ndarray) -> None:
    """The vestibular models' states in ``st`` settled on the present error (otolith: the
    specific-force error e_W of the gantry's present acceleration and attitude; canal: the
    present tilt rates), x = -A^-1 B u. A plan that takes over from the filters then starts
    from the error as it is, not from the memory of what the filters made the pilot feel:
    undoing that history took heave to 0.9 m/s^2 at a return."""
    q = st[S_Q:S_Q + 4]
    fW = np.array(qrotate((q[0], q[1], q[2], q[3]), (float(f_B[0]), float(f_B[1]), float(f_B[2]))))
    e = st[S_A:S_A + 3] - np.array([0.0, 0.0, G0]) - fW
    xo = -np.linalg.solve(Ao, Bo)
    xc = -np.linalg.solve(Ac, Bc)
    for i in range(3):
        st[S_OTO + 2 * i:S_OTO + 2 * i + 2] = xo * e[i]
    for i in range(2):
        st[S_CANAL + 3 * i:S_CANAL + 3 * i + 3] = xc * st[S_MPC_OM + i]


def tilt_from_level(st: np.ndarray) -> float:
    """Angle [rad] between the cockpit's z axis and W's (0: level)."""
    q1, q2 = st[S_Q + 1], st[S_Q + 2]
    return math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (q1 * q1 + q2 * q2))))


_DRIVERS = itertools.count()


@dataclass
class MpcDriver:
    """The planner's side of the engine's ticks: makes requests, takes plans, decides the
    fallback (module doc). ``k``: the index of the next tick."""

    design: MpcDesign
    solver: object = field(default_factory=SyncSolver)  # submit(design, request), take(apply_k)
    serial: int = field(default_factory=lambda: next(_DRIVERS))
    k: int = 0
    pending: int | None = None
    last_plan_k: int = -(1 << 40)
    counters: collections.Counter = field(default_factory=collections.Counter)
    solve_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    iterations: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    last_status: str = ""

    def before_tick(self, st: np.ndarray, pl: np.ndarray, f_B: np.ndarray | None = None) -> None:
        """At the boundary before tick k: take the plan due now, or decide to fall back
        (f_B: the vehicle's specific force in force, for a return's settled start)."""
        d = self.design
        if self.pending is not None and self.pending <= self.k:
            res = self.solver.take(self.pending)  # type: ignore[attr-defined]
            due, self.pending = self.pending, None
            if res is not None and (res.apply_k != due or res.driver != self.serial):
                res = None  # another request's, or a plan of the design before a retune
                self.counters["mpc_foreign"] += 1
            if res is None:
                self.counters["mpc_late"] += 1
            else:
                self.solve_s.append(res.solve_s)
                self.iterations.append(res.iterations)
                self.last_status = res.status
                if res.table is None:
                    self.counters["mpc_failed"] += 1
                elif 0.0 < st[S_MPC_FB] < 1.0 and st[S_MPC_FB_ON] > 0.5:
                    self.counters["mpc_during_fallback_blend"] += 1  # taken once fully fallen back
                else:
                    self._take(st, pl, res.table, f_B)
        if st[S_MPC_FB_ON] < 0.5 and self.k - self.last_plan_k > d.max_age_ticks:
            st[S_MPC_FB_ON] = 1.0
            self.counters["mpc_fallbacks"] += 1

    def _take(self, st: np.ndarray, pl: np.ndarray, table: np.ndarray, f_B: np.ndarray | None = None) -> None:
        d = self.design
        if st[S_MPC_FB_ON] > 0.5 and f_B is not None:
            settle_perception(st, *d.vestibular, f_B)  # as the plan's request did
        pl[L_STEPS] = d.N
        pl[L_STEP_TICKS] = d.step_ticks
        pl[L_U:L_U + table.size] = table.ravel()
        st[S_MPC_K] = 0.0
        st[S_MPC_FB] = 0.0
        st[S_MPC_FB_ON] = 0.0
        st[S_MPC_GAP_SET] = 0.0  # the next fallback takes its own gap
        self.last_plan_k = self.k
        self.counters["mpc_plans"] += 1

    def next_event(self) -> int:
        """The next tick index at which :meth:`advance_to` or :meth:`before_tick` may act
        (a batch replay runs the ticks up to it in one compiled call)."""
        d = self.design
        e = (self.k // d.solve_ticks + 1) * d.solve_ticks
        if self.pending is not None:
            e = min(e, max(self.pending, self.k + 1))
        age_k = self.last_plan_k + d.max_age_ticks + 1
        if age_k > self.k:
            e = min(e, age_k)
        return e

    def advance_to(self, k: int, ahead, seg: np.ndarray, tau: float, dt: float, st: np.ndarray, fb: np.ndarray,
                   fa: np.ndarray, fz: np.ndarray) -> None:
        """The ticks before tick k are done (tau: tick k's time [s]). Every ``solve_every_s``:
        a request for the plan to follow from tick k + L, made from the state the ticks
        k .. k + L - 1 lead to if no new input comes (``ahead(n, st_w, fz_w)`` runs the
        engine's ticks n ahead from tau on the copies st_w, fz_w: ~L x 2 us here; the
        nominal, ~0.5 ms, runs where the solver does). fb and fa are not copied: a retune
        replaces them, never writes into them."""
        self.k = k
        d = self.design
        if k % d.solve_ticks != 0 or self.pending is not None:
            return
        if tilt_from_level(st) > d.max_tilt_rad:
            self.counters["mpc_tilted"] += 1
            return
        st_w, fz_w = st.copy(), fz.copy()
        ahead(d.latency_ticks, st_w, fz_w)
        req = PlanRequest(k + d.latency_ticks, self.serial, st_w, fz_w, seg.copy(), fb, fa,
                          tau + d.latency_ticks * dt, dt, d.step_ticks, d.N, *d.vestibular)
        self.pending = req.apply_k
        self.counters["mpc_requests"] += 1
        self.solver.submit(d, req)  # type: ignore[attr-defined]

    def status(self) -> dict:
        s = sorted(self.solve_s)
        return {"counters": dict(self.counters), "last_status": self.last_status,
                "solve_ms_p50": 1e3 * s[len(s) // 2] if s else None,
                "solve_ms_max": 1e3 * s[-1] if s else None,
                "iterations_max": max(self.iterations) if self.iterations else None}
