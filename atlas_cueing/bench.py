"""``atlas-cueing bench``: timing figures, measured here and now (the machine is shared:
compare ratios within one run, not absolute numbers across runs)."""

from __future__ import annotations

import time

import numpy as np

from .config import PlatformConfig
from .engine import CueingEngine, VehicleRecording, replay_chunks
from .maneuvers import MANEUVERS, maneuver
from .mpc import MpcSolver, PlanRequest, PlanResult


def _mixed_recording(minutes: float = 10.0) -> VehicleRecording:
    """Every test manoeuvre back to back at 120 Hz, repeated to ``minutes``."""
    parts = [maneuver(n) for n in MANEUVERS]
    t, f, w, q = [], [], [], []
    t0 = 0.0
    while t0 < minutes * 60:
        for p in parts:
            t.append(p.t + t0)
            f.append(p.f_B)
            w.append(p.w_B)
            q.append(p.q_NB)
            t0 = t[-1][-1] + 1 / 120
    return VehicleRecording(np.concatenate(t), np.concatenate(f), np.concatenate(w), np.concatenate(q))


def _timed_ticks(eng: CueingEngine, rec: VehicleRecording, n: int, after=None) -> np.ndarray:
    """Each of n streaming ticks of ``eng`` over ``rec`` timed alone [us], the first 100
    left out; ``after()`` runs between ticks, untimed."""
    times = np.empty(n)
    j = 0
    pc = time.perf_counter_ns
    for k in range(n):
        tau = k * eng.dt
        while j < len(rec) and rec.t[j] <= tau:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        t0 = pc()
        eng.tick(tau)
        times[k] = pc() - t0
        if after is not None:
            after()
    return times[100:] / 1000.0


def bench_tick(cfg: PlatformConfig, n: int = 20000) -> dict[str, float]:
    """Cueing plus kinematics for one tick through the streaming path, in one process."""
    times = _timed_ticks(CueingEngine(cfg), maneuver("coordinated_turn"), n)
    return {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99))}


def bench_batch(cfg: PlatformConfig, minutes: float = 10.0, repeats: int = 3) -> float:
    """Replay throughput [ticks/s]: ten minutes of mixed manoeuvres at 120 Hz into 1 kHz
    commands, filter design and conditioning included, best of three."""
    rec = _mixed_recording(minutes)
    warm = VehicleRecording(rec.t[:200], rec.f_B[:200], rec.w_B[:200], rec.q_NB[:200])
    for _ in replay_chunks(cfg, warm):
        pass
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        ticks = sum(len(c) for c in replay_chunks(cfg, rec))
        best = max(best, ticks / (time.perf_counter() - t0))
    return best


class _DeferredSolver:
    """The mpc mode's solver as a live stage runs it (apart from the tick), timed apart."""

    def __init__(self) -> None:
        self._cls = MpcSolver
        self.solver: MpcSolver | None = None
        self.req: PlanRequest | None = None
        self.result: PlanResult | None = None
        self.plan_s: list[float] = []

    def submit(self, d, req: PlanRequest) -> None:
        if self.solver is None or self.solver.d is not d:
            self.solver = self._cls(d)
        self.req = req

    def work(self) -> None:
        if self.req is not None and self.solver is not None:
            t0 = time.perf_counter()
            self.result = self.solver.solve(self.req)
            self.plan_s.append(time.perf_counter() - t0)
            self.req = None

    def take(self, apply_k: int):
        r, self.result = self.result, None
        return r if r is not None and r.apply_k == apply_k else None


def bench_mpc(cfg: PlatformConfig, n: int = 20000) -> dict:
    """The mpc mode on a coordinated turn: the control thread's tick (the plan followed,
    and every solve period the request made: the ticks run ahead to the plan's start) and,
    apart, each plan (the nominal run ahead and the OSQP solve, a worker's job live)."""
    c = cfg.model_copy(deep=True)
    c.cueing.mode = "mpc"
    solver = _DeferredSolver()
    eng = CueingEngine(c, mpc_solver=solver)
    times = _timed_ticks(eng, maneuver("coordinated_turn"), n, solver.work)
    plan = np.array(solver.plan_s[5:]) * 1e3
    assert eng.mpc is not None
    return {"tick_us": {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99)),
                        "max": float(times.max())},
            "plan_ms": {"p50": float(np.percentile(plan, 50)), "p99": float(np.percentile(plan, 99)),
                        "max": float(plan.max())},
            "solves_per_s": 1.0 / c.cueing.mpc.solve_every_s,
            "counters": dict(eng.mpc.counters)}


def run_bench(cfg: PlatformConfig, quick: bool = False) -> dict:
    """The in-process figures (the pipeline's come from the service shells). ``quick``: a
    smoke run (a tenth of the ticks, one minute of replay once): rougher figures."""
    n, minutes, repeats = (3000, 1.0, 1) if quick else (20000, 10.0, 3)
    return {"tick_us": bench_tick(cfg, n), "batch_ticks_per_s": bench_batch(cfg, minutes, repeats),
            "mpc": bench_mpc(cfg, n)}
