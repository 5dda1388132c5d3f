"""The workspace manager never lets the gantry leave its limits, whatever it is asked."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from atlas_cueing.workspace import brake_speed, limit_axis

DT = 1e-3


@njit(cache=False)
def drive(p_d, v_d, a_d, P, V, A, J, kp, kv):
    n = p_d.shape[0]
    out = np.zeros((n, 4))
    p = v = a = 0.0
    for k in range(n):
        p, v, a, c = limit_axis(p, v, a, p_d[k], v_d[k], a_d[k], P, V, A, J, kp, kv, DT)
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = p, v, a, c
    return out


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    amp=st.floats(0.1, 50.0),
    P=st.floats(0.2, 2.0),
    V=st.floats(0.2, 3.0),
    A=st.floats(1.0, 15.0),
    jerk_ratio=st.floats(2.0, 40.0),
)
def test_random_aggressive_demands_never_cross_a_limit(seed, amp, P, V, A, jerk_ratio):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 20, DT)
    # sum of random sinusoids and steps, far beyond the stroke
    p_d = np.zeros_like(t)
    for _ in range(4):
        w = rng.uniform(0.2, 15.0)
        p_d += amp * rng.uniform(-1, 1) * np.sin(w * t + rng.uniform(0, 6.3))
    p_d += amp * np.repeat(rng.uniform(-1, 1, 20), len(t) // 20 + 1)[: len(t)]
    v_d = np.gradient(p_d, DT)
    a_d = np.gradient(v_d, DT)
    J = A * jerk_ratio
    out = drive(p_d, v_d, a_d, P, V, A, J, 64.0, 16.0)
    p, v, a = out[:, 0], out[:, 1], out[:, 2]
    assert np.abs(p).max() <= P
    assert np.abs(v).max() <= V * (1 + 1e-9)
    assert np.abs(a).max() <= A * (1 + 1e-9)
    assert np.abs(np.diff(np.concatenate([[0.0], a]))).max() <= J * DT * (1 + 1e-9)
    assert out[:, 3].sum() == 0, "the last-resort clamp acted"


def test_within_the_workspace_the_demand_is_tracked():
    t = np.arange(0, 10, DT)
    p_d = 0.2 * np.sin(0.5 * t)
    v_d = 0.1 * np.cos(0.5 * t)
    a_d = -0.05 * np.sin(0.5 * t)
    out = drive(p_d, v_d, a_d, 1.0, 1.2, 6.0, 60.0, 64.0, 16.0)
    assert np.abs(out[1000:, 0] - p_d[1000:]).max() < 1e-3


def test_brake_speed_stops_within_the_distance():
    for d in (0.01, 0.1, 0.5, 1.0):
        v = brake_speed(d, 6.0, 60.0)
        tj = 2 * 6.0 / 60.0  # jerk ramp to full deceleration and back, then A/2 braking
        assert abs(v * tj + v * v / (2 * 3.0) - d) < 1e-12
    assert brake_speed(-0.1, 6.0, 60.0) == 0.0
