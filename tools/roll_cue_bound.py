"""What any cueing could reach on the roll (or pitch) cue of a recording, and what it takes.

    python tools/roll_cue_bound.py FLIGHT.csv [--axis roll|pitch] [--preview 0,0.25,0.5,1] [--lam 10,1,0.3]
    python tools/roll_cue_bound.py AIRCRAFT --stick [...]   # fly it in JSBSim, add a stick predictor

A roll cue tilts gravity into the cockpit: the pilot feels a lateral specific force that the
vehicle's pilot does not, unless the gantry accelerates sideways to cancel it, which its
stroke allows only briefly. This tool measures that trade-off on one axis pair (roll rate
and lateral force, or pitch rate and longitudinal force) with a small-angle linear model:

    tilt phi' = om, om' = alpha;   gantry y' = v, v' = a, a' = j;
    cockpit force f_c = a - G0 phi (roll; pitch: a + G0 theta);
    perceived errors: e_w = canal(om - p), e_f = otolith(f_c - f_v)

(the canal and otolith models of the default config's ``perception``; p and f_v the
vehicle's body rate and specific force; the gantry's limits of the default config as
constraints). The cost is sum e_w^2 + lam sum (e_f / (0.4 G0))^2 + a little gantry excursion.

* ``no cue``: the error of giving no roll at all (the perceived vehicle rate itself);
* ``optimum``: the whole flight as one QP, knowing all of it in advance: a lower bound on
  the roll error of any cueing at that lateral error (it pre-rolls against a coming roll);
* ``causal, preview P``: a receding-horizon planner (OSQP) that replans every 0.1 s over
  ``--horizon`` seconds, knowing the vehicle's true p and f_v for the next P seconds and
  holding them after: P = 0 holds the present rate over the horizon;
* ``causal, decay tau`` (``--decay``): the same planner, the rate predicted to decay from
  its present value; ``causal, stick predictor`` (``--stick``): predicted from the pilot's
  stick (:func:`stick_predictor`).

At 20 Hz (the canals and otoliths sit below 10 rad/s); docs/cueing.md, "What a causal cue
can reach", has the numbers and what they mean for the targets.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg import expm

from atlas_cueing import filters as flt
from atlas_cueing.config import default_config
from atlas_cueing.engine import VehicleRecording
from atlas_cueing.frames import G0
from atlas_cueing.mpc import AxisModel, condense
from atlas_cueing.perception import perceived, vehicle_signals
from atlas_cueing.vehicle_io import read_vehicle_csv

DT = 0.05
REPLAN_STEPS = 2


@dataclass
class Problem:
    t: np.ndarray
    p: np.ndarray        # vehicle body rate about the axis [rad/s]
    fv: np.ndarray       # vehicle specific force along the coupled axis [m/s^2]
    no_cue: float        # RMS of the perceived vehicle rate [rad/s]
    f_hat: float         # mean magnitude of the vehicle's perceived specific force [m/s^2]
    Ad: np.ndarray
    Bu: np.ndarray       # inputs (alpha, jerk)
    Ed: np.ndarray       # demands (p, f_v)
    Cw: np.ndarray       # perceived rate error = Cw x
    Cf: np.ndarray       # perceived force error = Cf x
    limits: np.ndarray   # |y|, |v|, |a|, |j|


def problem(path: str, axis: str) -> Problem:
    return problem_of(read_vehicle_csv(path), axis)


def problem_of(rec: VehicleRecording, axis: str) -> Problem:
    cfg = default_config()
    per, lim = cfg.perception, cfg.gantry.limits
    ri, fi = (0, 1) if axis == "roll" else (1, 0)
    t = np.arange(rec.t[0], rec.t[-1], DT)
    vs = vehicle_signals(rec, t)
    pv = perceived(vs, per, DT)
    Ac, Bc, Cc = flt.state_space(flt.canal(per.canal.tL_s[ri], per.canal.tS_s, per.canal.tA_s))
    Ao, Bo, Co = flt.state_space(flt.otolith(per.otolith.K, per.otolith.tL_s, per.otolith.tS_s, per.otolith.tA_s))
    nc, no = len(Bc), len(Bo)
    nx, ic, io = 5 + nc + no, 5, 5 + nc
    # x = [phi, om, y, v, a, canal (nc), otolith (no)], w = [alpha, jerk, p, f_v]
    A = np.zeros((nx, nx))
    B = np.zeros((nx, 4))
    A[0, 1] = A[2, 3] = A[3, 4] = 1.0
    B[1, 0] = B[4, 1] = 1.0
    A[ic:ic + nc, ic:ic + nc] = Ac
    A[ic:ic + nc, 1] = Bc          # canal(om - p)
    B[ic:ic + nc, 2] = -Bc
    # roll right tilts gravity to -y in the cockpit (f = a - G0 phi); pitch up to +x
    A[io:io + no, io:io + no] = Ao
    A[io:io + no, 4] = Bo
    A[io:io + no, 0] = (-G0 if axis == "roll" else G0) * Bo
    B[io:io + no, 3] = -Bo         # otolith(f_c - f_v)
    # exact discretisation with inputs held over a step
    M = expm(np.block([[A, B], [np.zeros((4, nx + 4))]]) * DT)
    Cw = np.zeros(nx)
    Cw[ic:ic + nc] = Cc
    Cf = np.zeros(nx)
    Cf[io:io + no] = Co
    g = 1 if axis == "roll" else 0
    return Problem(t=t, p=vs.w[:, ri], fv=vs.f[:, fi],
                   no_cue=float(np.sqrt(np.mean(pv.w[:, ri] ** 2))),
                   f_hat=float(np.mean(np.linalg.norm(pv.f, axis=1))),
                   Ad=M[:nx, :nx], Bu=M[:nx, nx:nx + 2], Ed=M[:nx, nx + 2:], Cw=Cw, Cf=Cf,
                   limits=np.array([lim.position_m[g], lim.velocity_m_s[g], lim.acceleration_m_s2[g],
                                    lim.jerk_m_s3[g]]))


def _stage_cost(pr: Problem, lam: float, w_pos: float) -> np.ndarray:
    q = np.outer(pr.Cw, pr.Cw) + lam * np.outer(pr.Cf, pr.Cf) / (0.4 * G0) ** 2
    q[2, 2] += w_pos
    q[3, 3] += w_pos
    return q


def _report(pr: Problem, X: np.ndarray) -> dict[str, float]:
    ew, ef = X @ pr.Cw, X @ pr.Cf
    return {"rate_error_rms": float(np.sqrt(np.mean(ew ** 2))), "force_error_rms": float(np.sqrt(np.mean(ef ** 2))),
            "max_tilt_deg": float(np.degrees(np.abs(X[:, 0]).max())), "max_excursion_m": float(np.abs(X[:, 2]).max())}


def optimum(pr: Problem, lam: float, w_pos: float) -> dict[str, float]:
    """The whole flight as one sparse QP (states and inputs unknown), starting at rest."""
    nx, n = pr.Ad.shape[0], len(pr.t) - 1
    nz = (n + 1) * nx + 2 * n
    # x_{k+1} = Ad x_k + Bu u_k + Ed d_k, x_0 = 0
    Ax = sp.kron(sp.eye(n + 1), -sp.identity(nx)) + sp.kron(sp.eye(n + 1, k=-1), sp.csr_matrix(pr.Ad))
    Ax = Ax.tolil()
    Ax[0:nx, :] = 0
    Ax[0:nx, 0:nx] = -np.eye(nx)
    Aeq = sp.hstack([Ax, sp.vstack([sp.csr_matrix((nx, 2 * n)), sp.kron(sp.eye(n), sp.csr_matrix(pr.Bu))])])
    d = np.column_stack([pr.p[:-1], pr.fv[:-1]])
    beq = np.concatenate([np.zeros(nx), -(d @ pr.Ed.T).ravel()])
    sel_x = sp.kron(sp.eye(n + 1), sp.csr_matrix(np.eye(nx)[2:5]))
    sel = sp.block_diag([sel_x, sp.kron(sp.eye(n), sp.csr_matrix([[0.0, 1.0]]))])
    bx = np.concatenate([np.tile(pr.limits[:3], n + 1), np.full(n, pr.limits[3])])
    Pm = sp.block_diag([sp.kron(sp.eye(n + 1), sp.csr_matrix(_stage_cost(pr, lam, w_pos))),
                        sp.diags(np.tile([1e-6, 1e-8], n))]).tocsc()
    s = osqp.OSQP()
    s.setup(sp.triu(Pm, format="csc"), np.zeros(nz), sp.vstack([Aeq, sel]).tocsc(),
            np.concatenate([beq, -bx]), np.concatenate([beq, bx]), verbose=False, eps_abs=1e-5, eps_rel=1e-5,
            max_iter=50000, polishing=False)
    r = s.solve(raise_error=False)
    return {**_report(pr, r.x[:(n + 1) * nx].reshape(n + 1, nx)), "status": r.info.status}


def receding(pr: Problem, lam: float, w_pos: float, horizon_s: float, preview_s: float,
             predict: Callable[[int, int], np.ndarray] | None = None) -> dict[str, float]:
    """Replan every REPLAN_STEPS over horizon_s, the vehicle known preview_s ahead and held
    after (or, given ``predict(k, N)``, its rate over the horizon from a predictor, the force
    held); the first REPLAN_STEPS of each plan are applied to the true vehicle motion."""
    nx, N = pr.Ad.shape[0], round(horizon_s / DT)
    Sx, Su, Sd = condense(AxisModel(pr.Ad, pr.Bu, pr.Ed), N)
    Q = np.kron(np.eye(N), _stage_cost(pr, lam, w_pos))
    H = Su.T @ Q @ Su + np.diag(np.tile([1e-4, 1e-6], N))
    sel = np.kron(np.eye(N), np.eye(nx)[2:5])
    G = sel @ Su
    bx = np.tile(0.95 * pr.limits[:3], N)
    bu = np.tile([1e3, 0.95 * pr.limits[3]], N)
    s = osqp.OSQP()
    s.setup(sp.triu(sp.csc_matrix(0.5 * (H + H.T)), format="csc"), np.zeros(2 * N),
            sp.csc_matrix(np.vstack([G, np.eye(2 * N)])), -np.concatenate([bx, bu]), np.concatenate([bx, bu]),
            verbose=False, eps_abs=1e-6, eps_rel=1e-6, max_iter=40000)
    n_pv = round(preview_s / DT)
    x = np.zeros(nx)
    X = np.zeros((len(pr.t), nx))
    plan = np.zeros((N, 2))
    failed = 0
    j = 0
    for k in range(len(pr.t)):
        X[k] = x
        if k % REPLAN_STEPS == 0:
            if predict is None:
                idx = np.minimum(k + np.minimum(np.arange(N), n_pv), len(pr.t) - 1)
                rate, force = pr.p[idx], pr.fv[idx]
            else:
                rate, force = predict(k, N), np.full(N, pr.fv[k])
            free = Sx @ x + Sd @ np.column_stack([rate, force]).ravel()
            off = sel @ free
            s.update(q=Su.T @ Q @ free, l=-np.concatenate([bx + off, bu]), u=np.concatenate([bx - off, bu]))
            r = s.solve(raise_error=False)
            if r.info.status in ("solved", "solved inaccurate"):
                plan = r.x.reshape(N, 2)
            else:  # keep following the last plan
                failed += 1
                plan = np.vstack([plan[j:], np.zeros((j, 2))])
            j = 0
        x = pr.Ad @ x + pr.Bu @ plan[j] + pr.Ed @ np.array([pr.p[k], pr.fv[k]])
        j += 1
    return {**_report(pr, X), "failed_solves": failed}


def _relax(p0: float, p_ss: float, a: float, N: int) -> np.ndarray:
    """p over N steps from p0 toward p_ss at the rate a <= 0 [1/s]: p_ss + (p0 - p_ss) exp(a s)."""
    return p_ss + (p0 - p_ss) * np.exp(a * np.arange(N) * DT)


STICK = {"roll": ("fcs/aileron-cmd-norm", "accelerations/pdot-rad_sec2"),
          "pitch": ("fcs/elevator-cmd-norm", "accelerations/qdot-rad_sec2")}


def stick_predictor(aircraft: str, axis: str) -> tuple[Problem, Callable[[int, int], np.ndarray], str]:
    """Fly the judging flight in JSBSim, keeping the pilot's stick, and predict the body rate
    from it: the first-order model p' = a p + b delta + c (c: the trim), fitted by least
    squares to the whole flight (an optimistic fit: the same flight it predicts), and, with
    the stick held from now on, p(t + s) = p_ss + (p(t) - p_ss) exp(a s), p_ss = -(b delta + c) / a."""
    from atlas_cueing.flights import fly

    stick, accel = STICK[axis]
    props: dict[str, np.ndarray] = {stick: np.empty(0), accel: np.empty(0)}
    rec = fly(aircraft, properties=props)
    pr = problem_of(rec, axis)
    i = 0 if axis == "roll" else 1
    rate = rec.w_B[:, i]
    M = np.column_stack([rate, props[stick], np.ones_like(rate)])
    (a, b, c), *_ = np.linalg.lstsq(M, props[accel], rcond=None)
    fit = 1.0 - np.var(props[accel] - M @ np.array([a, b, c])) / np.var(props[accel])
    delta = np.interp(pr.t, rec.t, props[stick])

    def predict(k: int, N: int) -> np.ndarray:
        p_ss = -(b * delta[k] + c) / a if a < 0.0 else pr.p[k]  # an unstable fit predicts nothing
        return _relax(pr.p[k], p_ss, min(a, 0.0), N)

    return pr, predict, (f"{axis} rate' = {a:.2f} rate + {b:.2f} stick + {c:.3f} (R^2 {fit:.2f}, "
                         f"time constant {-1 / a:.2f} s)")


def decay_predictor(pr: Problem, tau_s: float) -> Callable[[int, int], np.ndarray]:
    """No data at all: the rate now, decaying to nothing with tau_s, p(t + s) = p(t) exp(-s / tau)
    (a pilot rolls into a bank and stops)."""
    def predict(k: int, N: int) -> np.ndarray:
        return _relax(pr.p[k], 0.0, -1.0 / tau_s, N)

    return predict


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("flight")
    ap.add_argument("--axis", choices=("roll", "pitch"), default="roll")
    ap.add_argument("--lam", default="10", help="weights of the perceived force error, comma-separated: "
                    "more than one traces the trade-off between the rate and the force error")
    ap.add_argument("--position-weight", type=float, default=0.01)
    ap.add_argument("--horizon", type=float, default=2.0, help="[s]")
    ap.add_argument("--preview", default="0,0.25,0.5,1", help="seconds of the vehicle's future known, comma-separated")
    ap.add_argument("--no-optimum", action="store_true", help="skip the whole-flight QP")
    ap.add_argument("--decay", default="", help="time constants [s], comma-separated: add a planner that "
                    "predicts the rate decaying from its present value (decay_predictor)")
    ap.add_argument("--stick", action="store_true",
                    help="FLIGHT is a JSBSim aircraft: fly the judging flight and add a planner that predicts "
                         "the rate from the pilot's stick (stick_predictor)")
    a = ap.parse_args(argv)
    predict = None
    if a.stick:
        pr, predict, fit = stick_predictor(a.flight, a.axis)
        name = a.flight
        print(f"{name}: {fit}")
    else:
        pr = problem(a.flight, a.axis)
        name = Path(a.flight).stem
    print(f"{name} {a.axis}: no cue {pr.no_cue:.4f} rad/s; perceived |f| {pr.f_hat:.2f} m/s^2")
    for lam in (float(x) for x in a.lam.split(",")):
        rows = [] if a.no_optimum else [("optimum (all known)", optimum(pr, lam, 0.0))]  # the limits hold the gantry
        for pv in (float(x) for x in a.preview.split(",")):
            rows.append((f"causal, preview {pv:g} s", receding(pr, lam, a.position_weight, a.horizon, pv)))
        if predict is not None:
            rows.append(("causal, stick predictor", receding(pr, lam, a.position_weight, a.horizon, 0.0, predict)))
        for tau in (float(x) for x in a.decay.split(",") if x):
            rows.append((f"causal, decay {tau:g} s", receding(pr, lam, a.position_weight, a.horizon, 0.0,
                                                              decay_predictor(pr, tau))))
        for label, r in rows:
            frac = r["rate_error_rms"] / pr.no_cue
            # the angle between the perceived force vectors that this force error alone makes
            dir_deg = math.degrees(math.atan2(r["force_error_rms"], pr.f_hat))
            print(f"  lam {lam:<5g} {label:24s} rate error {r['rate_error_rms']:.4f} rad/s ({frac:.2f} of no cue)"
                  f" | force error {r['force_error_rms']:.3f} m/s^2 (direction ~{dir_deg:.1f} deg)"
                  f" | tilt <= {r['max_tilt_deg']:.1f} deg, excursion <= {r['max_excursion_m']:.2f} m"
                  + (f" | {r['failed_solves']} failed solves" if r.get("failed_solves") else ""), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
