"""The model-predictive mode (``cueing.mode: mpc``): plans inside their constraints, the
filter mode's steady state, the fallback without a step, no false lateral cue at a roll
onset, and the batch replay equal to the streaming engine."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from atlas_cueing.config import default_config
from atlas_cueing.engine import CueingEngine, VehicleRecording, replay, stream
from atlas_cueing.frames import G0
from atlas_cueing.maneuvers import maneuver
from atlas_cueing.mpc import MpcSolver, PlanRequest, SyncSolver, design_mpc
from atlas_cueing.perception import cockpit_signals, evaluate, perceived
from atlas_cueing.washout import C_A, C_OM, C_P, C_Q, C_V, S_MPC_A, S_MPC_FB, S_MPC_FB_ON, S_MPC_P

DT = 1e-3


def mpc_config(**mpc):
    cfg = default_config()
    cfg.cueing.mode = "mpc"
    for k, v in mpc.items():
        setattr(cfg.cueing.mpc, k, v)
    return cfg


CFG = mpc_config()
DESIGN = design_mpc(CFG)


def _follow(table: np.ndarray, x0: np.ndarray, step_ticks: int, dt: float) -> np.ndarray:
    """Independent of the QP's condensed matrices: a gantry axis (p, v, a) following the
    plan's jerks tick by tick, integrated exactly for a held jerk; the state at each node."""
    p, v, a = x0
    nodes = []
    for j in table:
        for _ in range(step_ticks):
            p, v, a = p + v * dt + a * dt * dt / 2 + j * dt ** 3 / 6, v + a * dt + j * dt * dt / 2, a + j * dt
        nodes.append((p, v, a))
    return np.array(nodes)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_plan_keeps_the_gantry_and_tilt_limits_on_random_states_and_demands(data):
    """Random start states inside the limits and random demands (sustained forces up to
    0.6 g, tilt rates up to the limit): each plan, followed tick by tick, keeps |p|, |v|,
    |a|, |j| within limit_fraction of the gantry's limits and the tilt rates within the
    tilt rate limit, at every node."""
    lim, m = CFG.gantry.limits, CFG.cueing.mpc
    c = m.limit_fraction
    R = math.radians(CFG.cueing.tilt.rate_limit_deg_s) / math.sqrt(2.0)  # per axis: |om| <= R in all
    f = st.floats(-1.0, 1.0)
    x0 = []
    for ax in range(3):
        p = data.draw(f) * 0.6 * c * lim.position_m[ax]
        v = data.draw(f) * 0.2 * c * lim.velocity_m_s[ax]
        a = data.draw(f) * 0.2 * c * lim.acceleration_m_s2[ax]
        oto = np.array([data.draw(f), data.draw(f)]) * 2.0
        if ax < 2:
            canal = np.array([data.draw(f) for _ in range(3)]) * 0.05
            x0.append(np.concatenate([[p, v, a, 0.0, 0.0], oto, canal]))
        else:
            x0.append(np.concatenate([[p, v, a], oto]))
    om0 = np.array([data.draw(f), data.draw(f)]) * 0.9 * R
    N = DESIGN.N
    r = np.column_stack([np.full(N, data.draw(f) * 0.6 * G0), np.full(N, data.draw(f) * 0.6 * G0),
                         np.full(N, data.draw(f) * 3.0)])
    r += np.cumsum(np.array([[data.draw(f) * 0.05 for _ in range(3)]] * N), axis=0)  # a drift over the horizon
    req = PlanRequest(0, -1, np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), 0.0, DT,
                      DESIGN.step_ticks, N, *DESIGN.vestibular, x0=tuple(x0), om0=om0, r=r)
    res = MpcSolver(DESIGN).solve(req)
    if res.table is None:
        # a plan the solver did not bring inside every bound is refused, never followed (the
        # engine falls back: test_a_failed_or_late_solve_falls_back_to_the_filters_and_back_
        # without_a_step); one loop run found such a case (400 iterations, an initial tilt
        # rate against a 0.6 g lateral demand), refused by the solver's own check of the
        # bounds. A refusal names why: a failed solve's status, or the bound not kept.
        assert res.status not in ("solved", "solved inaccurate", "maximum iterations reached"), res.status
        return
    tol = 1e-3
    for ax in range(3):
        nodes = _follow(res.table[:, ax], x0[ax][:3], DESIGN.step_ticks, DT)
        for i, L in enumerate((lim.position_m[ax], lim.velocity_m_s[ax], lim.acceleration_m_s2[ax])):
            assert np.abs(nodes[:, i]).max() <= c * L * (1 + tol) + 1e-6, (ax, i)
        assert np.abs(res.table[:, ax]).max() <= c * lim.jerk_m_s3[ax] * (1 + tol)
    for ax in range(2):
        om = om0[ax] + np.cumsum(res.table[:, 3 + ax]) * m.step_s
        assert np.abs(om).max() <= R * (1 + tol) + 1e-6
        assert np.abs(res.table[:, 3 + ax]).max() <= math.radians(m.tilt_acceleration_limit_deg_s2) * (1 + tol)


def _sustained(f_x: float, seconds: float) -> VehicleRecording:
    t = np.arange(0.0, seconds, 1 / 120)
    ramp = np.clip((t - 1.0) / 2.0, 0.0, 1.0)
    f = np.column_stack([f_x * ramp, np.zeros_like(t), np.full_like(t, -G0)])
    return VehicleRecording(t=t, f_B=f, w_B=np.zeros((len(t), 3)), q_NB=np.tile([1.0, 0, 0, 0], (len(t), 1)))


def _tilt_deg(out: np.ndarray) -> float:
    """The cockpit's pitch from level at the last tick [deg]."""
    q = out[-1, 1 + C_Q:1 + C_Q + 4]
    return math.degrees(math.asin(2 * (q[0] * q[2] - q[3] * q[1])))


def test_a_sustained_surge_gives_the_filter_modes_tilt_within_1_deg_and_the_gantry_home():
    """0.2 g held for a minute: the tilt cue of the unlimited mode (the specific
    force's direction, atan(f_x / g) = 11.3 deg) within 1 deg, the gantry's x and y back
    home, the sphere at rest. Heave sits a little off home: the sustained |f| = 1.02 g is
    an error no motion removes, and the planner trades a small excursion for a slightly
    smaller perceived one (weights.position), well inside the 0.5 m stroke."""
    rec = _sustained(0.2 * G0, 60.0)
    base = default_config()
    ref = replay(base, rec)
    out = replay(CFG, rec)
    expected = math.degrees(math.atan2(0.2 * G0, G0))
    assert abs(_tilt_deg(ref) - expected) < 0.5
    assert abs(_tilt_deg(out) - _tilt_deg(ref)) < 1.0, (_tilt_deg(out), _tilt_deg(ref))
    assert np.abs(out[-1, 1 + C_P:1 + C_P + 2]).max() < 0.02
    assert abs(out[-1, 1 + C_P + 2]) < 0.15
    assert np.abs(out[-1, 1 + C_OM:1 + C_OM + 3]).max() < math.radians(0.2)


class FailingSolver(SyncSolver):
    """Gives no plan (a failed solve) or none in time (late) for requests in a window."""

    def __init__(self, fail_from: int, fail_to: int, late: bool) -> None:
        super().__init__()
        self.fail_from, self.fail_to, self.late = fail_from, fail_to, late

    def take(self, apply_k: int):
        r = super().take(apply_k)
        if r is not None and self.fail_from <= apply_k < self.fail_to:
            if self.late:
                return None
            r.table, r.status = None, "primal infeasible"
        return r


def _stream(cfg, rec, solver=None, ticks=None):
    eng = CueingEngine(cfg, mpc_solver=solver)
    n = ticks or int(rec.t[-1] / DT)
    rows, fb = np.empty((n, eng.n_out)), np.empty(n)
    j = 0
    for k in range(n):
        tau = k * DT
        while j < len(rec) and rec.t[j] <= tau + 1e-12:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        rows[k] = eng.tick(tau)
        fb[k] = eng.st[S_MPC_FB]
    return eng, rows, fb


@pytest.mark.parametrize("late", [False, True])
def test_a_failed_or_late_solve_falls_back_to_the_filters_and_back_without_a_step(late):
    """Mid-turn the solver fails (or is late) for 2 s: the drives see no step. The mpc
    mode follows its last plan, then blends into the unlimited filters; when plans come
    again it takes back from where the filters are. Judged on the commands: the sphere's
    angular acceleration and the gantry's jerk never jump beyond what the run without a
    failure asks, and the fallback really happened (and ended)."""
    rec = maneuver("coordinated_turn", duration_s=14.0)
    eng_ok, ok, _ = _stream(CFG, rec)
    eng, rows, fb = _stream(CFG, rec, FailingSolver(5000, 7000, late))
    c = eng.mpc.counters
    assert c["mpc_fallbacks"] >= 1 and (c["mpc_late"] if late else c["mpc_failed"]) >= 90
    assert fb[5600:7000].max() == 1.0 and fb[-1] == 0.0  # fell back fully, then took back
    assert eng_ok.mpc.counters["mpc_fallbacks"] == 0 or eng_ok.mpc.counters["mpc_fallbacks"] == 1  # the start
    lim = CFG.gantry.limits
    for r in (rows, ok):
        jerk = np.abs(np.diff(r[:, C_A:C_A + 3], axis=0)) / DT
        assert (jerk <= np.array(lim.jerk_m_s3) * (1 + 1e-9)).all()
    # the gantry is not hurried across to the filters (nor back to a plan): its jerk stays a
    # quarter of the limit (a step absorbed by the workspace manager reaches the limit) and
    # its acceleration within 0.15 m/s^2 of the run without a failure's largest
    jerk = np.abs(np.diff(rows[4000:, C_A:C_A + 3], axis=0)) / DT
    assert (jerk.max(axis=0) <= 0.25 * np.array(lim.jerk_m_s3)).all(), jerk.max(axis=0)
    a, a_ok = np.abs(rows[4000:, C_A:C_A + 3]).max(axis=0), np.abs(ok[4000:, C_A:C_A + 3]).max(axis=0)
    assert (a <= a_ok + 0.15).all(), (a, a_ok)

    def steps(r):  # the sphere's angular acceleration change per tick [rad/s^2]
        om_dot = np.diff(r[:, C_OM:C_OM + 3], axis=0) / DT
        return np.abs(np.diff(om_dot, axis=0)).max(axis=1)

    s, s_ok = steps(rows), steps(ok)
    assert s[4000:].max() <= 1.5 * s_ok[4000:].max() + 0.05, (s[4000:].max(), s_ok[4000:].max())
    # the attitude never turns by more than the run without a failure turns in a tick
    for r in (rows,):
        q = r[:, C_Q:C_Q + 4]
        turn = 2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1))
        assert turn.max() < 0.01  # rad in a tick (10 rad/s)
    # positions and velocities stay continuous (within their limits per tick)
    assert (np.abs(np.diff(rows[:, C_P:C_P + 3], axis=0)) <= np.array(lim.velocity_m_s) * DT * 1.01).all()
    assert (np.abs(np.diff(rows[:, C_V:C_V + 3], axis=0)) <= np.array(lim.acceleration_m_s2) * DT * 1.01).all()


def test_a_roll_onset_in_a_coordinated_turn_gives_no_lateral_cue_above_threshold():
    """The roll into and out of a 30 deg coordinated turn tilts gravity into the cockpit;
    the planner cancels it (gantry and counter-tilt): the perceived lateral specific force
    stays below the otolith threshold throughout (the vehicle's is ~0)."""
    rec = maneuver("coordinated_turn", duration_s=30.0)
    out = replay(CFG, rec)
    pc = perceived(cockpit_signals(out), CFG.perception, DT)
    th = CFG.perception.otolith.threshold_m_s2
    assert np.abs(pc.f[:, 1]).max() < th, np.abs(pc.f[:, 1]).max()
    r = evaluate(CFG, rec, out)
    assert r["summary"]["false_cue_f_y_s"] == 0.0


def test_the_batch_replay_equals_the_streaming_engine_to_the_solvers_tolerance():
    rec = maneuver("aileron_roll", duration_s=8.0)
    a, b = replay(CFG, rec), stream(CFG, rec)
    assert a.shape == b.shape
    assert np.abs(a - b).max() < 1e-4


def test_on_the_manoeuvres_the_plans_keep_their_limits_and_the_gantry_follows_them():
    """Beyond the limits the workspace manager keeps in every mode: the plan itself stays
    within limit_fraction of the gantry's limits (2 % between its nodes, where it is not
    constrained), the command follows it (the workspace manager seldom has to step in: a
    centimetre at most, in the -1 g of negative_g, where its braking curve, A/2 after a
    jerk ramp, is more cautious than the plan's), and the last-resort clamp never acts.

    negative_g's half roll is followed to inverted flight (the follow of force-turning
    rotations): past ``max_tilt_deg`` the planner's small-tilt model does not hold, so the
    plans are followed up to the roll (t < 3 s) and the filters fly the inverted part."""
    lim, c = CFG.gantry.limits, CFG.cueing.mpc.limit_fraction
    bound = c * np.array([*lim.position_m, *lim.velocity_m_s, *lim.acceleration_m_s2]) * 1.02
    for name, max_dev, planned_s in (("aileron_roll", 0.002, 20.0), ("loop", 0.002, 20.0), ("negative_g", 0.02, 3.0)):
        rec = maneuver(name, duration_s=20.0)
        eng = CueingEngine(CFG)
        j, dev, peak, following, after = 0, 0.0, np.zeros(9), 0, 0
        for k in range(int(rec.t[-1] / DT)):
            while j < len(rec) and rec.t[j] <= k * DT + 1e-12:
                eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
                j += 1
            plan = eng.st[S_MPC_P:S_MPC_A + 3].copy() if eng.st[S_MPC_FB_ON] < 0.5 else None
            row = eng.tick(k * DT)
            if plan is not None:
                following += k * DT < planned_s
                after += k * DT >= planned_s + 1.0
                dev = max(dev, float(np.abs(row[C_P:C_P + 3] - plan[:3]).max()))
                peak = np.maximum(peak, np.abs(plan))
        assert following > 0.95 * min(k, planned_s / DT), name
        assert after == 0, name
        assert (peak <= bound).all(), (name, peak, bound)
        assert dev <= max_dev, (name, dev)
        assert eng.clamp_count == 0


@pytest.mark.parametrize(("field", "value", "words"), [
    ("latency_s", 0.02, "shorter than solve_every_s"),
    ("max_plan_age_s", 1.0, "shorter than twice"),
    ("max_plan_age_s", 0.02, "shorter than a solve period"),
])
def test_an_mpc_config_that_cannot_work_is_refused_with_the_field_named(field, value, words):
    from atlas_cueing.config import ConfigError, parse_config

    data = default_config().model_dump(mode="json")
    data["cueing"]["mpc"][field] = value
    with pytest.raises(ConfigError, match=words):
        parse_config(data)


def test_a_diagonal_demand_tilts_no_faster_than_the_tilt_rate_limit():
    """A sustained 0.25 g forward and 0.25 g to the right: the cockpit tilts about a
    diagonal axis; the rate of the tilt as a whole stays within tilt.rate_limit_deg_s (as
    the unlimited mode's does), not sqrt(2) times it."""
    t = np.arange(0.0, 20.0, 1 / 120)
    ramp = np.clip((t - 1.0) / 0.5, 0.0, 1.0)
    f = np.column_stack([0.25 * G0 * ramp, 0.25 * G0 * ramp, np.full_like(t, -G0)])
    rec = VehicleRecording(t=t, f_B=f, w_B=np.zeros((len(t), 3)), q_NB=np.tile([1.0, 0, 0, 0], (len(t), 1)))
    out = replay(CFG, rec)
    rate = np.linalg.norm(out[:, 1 + C_OM:1 + C_OM + 3], axis=1)
    assert np.degrees(rate.max()) <= CFG.cueing.tilt.rate_limit_deg_s * 1.01, np.degrees(rate.max())


@pytest.mark.parametrize("change", ["weights", "grid"])
def test_a_live_retune_within_the_mpc_mode_gives_no_gantry_jolt(change):
    """Mid-turn a new planner takes over (a weight; or the horizon's grid, 15 x 0.1 s ->
    30 x 0.05 s): the plan in force is followed on and the new planner's first plan starts
    from its state, so the gantry's acceleration stays within 0.05 m/s^2 of what either
    config asks on its own. (A longer horizon is another matter: its planner holds heave at
    another place, and a live change moves it there: docs/cueing.md.)"""
    new = mpc_config(step_s=0.05, steps=30) if change == "grid" else mpc_config()
    if change == "weights":
        new.cueing.mpc.weights.specific_force = 50.0
    rec = maneuver("coordinated_turn", duration_s=12.0)
    eng = CueingEngine(CFG)
    rows = []
    j = 0
    for k in range(int(rec.t[-1] / DT)):
        while j < len(rec) and rec.t[j] <= k * DT + 1e-12:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        if k == 6000:
            eng.reconfigure(new)
        rows.append(eng.tick(k * DT).copy())
    rows = np.array(rows)
    alone = max(np.abs(replay(c, rec)[5000:, 1 + C_A:1 + C_A + 3]).max() for c in (CFG, new))
    assert np.abs(rows[5000:, C_A:C_A + 3]).max() <= alone + 0.05, (np.abs(rows[5000:, C_A:C_A + 3]).max(), alone)
    assert eng.mpc.counters["mpc_plans"] >= 290  # the new planner's plans taken from the first


def test_the_live_worker_takes_only_its_own_requests_plan_and_survives_a_failing_setup():
    """The cueing stage's worker (a thread): a plan is handed out only for the tick it was
    asked for; a plan of a planner before a retune is refused by the new one; an exception
    while the QP is set up is a failed plan, and the worker goes on."""
    import threading
    import time as _time

    from atlas_cueing.mpc import MpcDriver
    from atlas_cueing_services.mpc_worker import ThreadSolver

    eng = CueingEngine(CFG)  # a request from a real engine state
    rec = maneuver("coordinated_turn", duration_s=1.0)
    for k in range(40):
        eng.push(rec.t[k], rec.f_B[k], rec.w_B[k], rec.q_NB[k])
        eng.tick(k * DT)
    ws = ThreadSolver()
    try:
        d = eng.mpc.design
        old, new = MpcDriver(d, ws), MpcDriver(d, ws)
        st_w, fz_w = eng.st.copy(), eng.fz.copy()
        req = PlanRequest(100, old.serial, st_w, fz_w, eng.conditioner.segment.copy(), eng.fb, eng.fa, 0.1, DT,
                          d.step_ticks, d.N, *d.vestibular)
        ws.submit(d, req)
        deadline = _time.monotonic() + 30
        while ws._done is None and _time.monotonic() < deadline:
            _time.sleep(0.001)
        assert ws.take(99) is None  # another tick's
        res = ws.take(100)
        assert res is not None and res.table is not None and res.driver == old.serial
        # the new planner (after a retune) refuses the old planner's plan for its tick
        ws._done = res
        new.pending, new.k = 100, 100
        st = eng.st.copy()
        new.before_tick(st, eng.pl.copy(), np.zeros(3))
        assert new.counters["mpc_foreign"] == 1 and new.counters["mpc_plans"] == 0
        # a design whose QP cannot be set up: a failed plan, and the worker still solves
        bad = dataclasses.replace(d, n_u=d.n_u + 1)  # q's size is not the QP's: OSQP refuses the setup
        ws.submit(bad, dataclasses.replace(req, apply_k=200))
        while (ws._done is None or ws._done.apply_k != 200) and _time.monotonic() < deadline:
            _time.sleep(0.001)
        r = ws.take(200)
        assert r is not None and r.table is None and "solver error" in r.status
        assert any(t.name == "mpc-solver" and t.is_alive() for t in threading.enumerate())
        ws.submit(d, dataclasses.replace(req, apply_k=300, x0=()))
        while (ws._done is None or ws._done.apply_k != 300) and _time.monotonic() < deadline:
            _time.sleep(0.001)
        r = ws.take(300)
        assert r is not None and r.table is not None
    finally:
        ws.close()
