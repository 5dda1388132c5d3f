"""``atlas-cueing bench``: timing figures, measured here and now (the machine is shared:
compare ratios within one run, not absolute numbers across runs)."""

from __future__ import annotations

import time

import numpy as np

from .config import PlatformConfig
from .engine import CueingEngine, VehicleRecording, replay_chunks
from .maneuvers import MANEUVERS, maneuver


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


def bench_tick(cfg: PlatformConfig, n: int = 20000) -> dict[str, float]:
    """Cueing plus kinematics for one tick through the streaming path, in one process."""
    rec = maneuver("coordinated_turn")
    eng = CueingEngine(cfg)
    dt = eng.dt
    times = np.empty(n)
    j = 0
    pc = time.perf_counter_ns
    for k in range(n):
        tau = k * dt
        while j < len(rec) and rec.t[j] <= tau:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        t0 = pc()
        eng.tick(tau)
        times[k] = pc() - t0
    times = times[100:] / 1000.0
    return {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99))}


def bench_batch(cfg: PlatformConfig) -> float:
    """Replay throughput [ticks/s]: ten minutes of mixed manoeuvres at 120 Hz into 1 kHz
    commands, filter design and conditioning included, best of three."""
    rec = _mixed_recording(10.0)
    warm = VehicleRecording(rec.t[:200], rec.f_B[:200], rec.w_B[:200], rec.q_NB[:200])
    for _ in replay_chunks(cfg, warm):
        pass
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        ticks = sum(len(c) for c in replay_chunks(cfg, rec))
        best = max(best, ticks / (time.perf_counter() - t0))
    return best


def run_bench(cfg: PlatformConfig) -> dict:
    """The in-process figures (the pipeline's come from the service shells)."""
    return {"tick_us": bench_tick(cfg), "batch_ticks_per_s": bench_batch(cfg)}
