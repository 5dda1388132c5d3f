"""Input conditioning: the compiled Kalman step against filterpy; smooth, continuous output."""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from atlas_cueing.conditioning import (
    N_CH,
    P0_RATE,
    InputConditioner,
    condition_all,
    kf_step,
    noise_vectors,
    sample_segment,
)
from atlas_cueing.config import ConditioningConfig


def test_compiled_kalman_step_equals_filterpy():
    cfg = ConditioningConfig()
    q, r = noise_vectors(cfg)
    rng = np.random.default_rng(0)
    n = 400
    t = np.cumsum(rng.uniform(0.004, 0.03, n))
    z = np.cumsum(rng.normal(size=(n, N_CH)), axis=0) * 0.1
    refs = []
    for c in range(N_CH):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.array([z[0, c], 0.0])
        kf.P = np.diag([r[c], P0_RATE])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[r[c]]])
        refs.append(kf)
    x = np.zeros((N_CH, 2))
    x[:, 0] = z[0]
    P = np.zeros((N_CH, 2, 2))
    P[:, 0, 0] = r
    P[:, 1, 1] = P0_RATE
    for j in range(1, n):
        dt = t[j] - t[j - 1]
        kf_step(x, P, dt, z[j], q, r)
        for c, kf in enumerate(refs):
            F = np.array([[1.0, dt], [0.0, 1.0]])
            kf.predict(F=F, Q=Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q[c]))
            kf.update(z[j, c])
            np.testing.assert_allclose(x[c], kf.x.ravel(), rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(P[c], kf.P, rtol=1e-9, atol=1e-15)


def test_streaming_conditioner_equals_the_batch_one():
    cfg = ConditioningConfig()
    q, r = noise_vectors(cfg)
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.01, 0.025, 200))
    z = rng.normal(size=(200, N_CH))
    qn = np.tile([1.0, 0, 0, 0], (200, 1))
    segs = condition_all(t, z, qn, q, r, 1e-3, cfg.max_extrapolation_s)
    c = InputConditioner(cfg, 1e-3)
    for j in range(200):
        c.update(t[j], z[j], qn[j])
        np.testing.assert_array_equal(c.segment, segs[j])


def test_conditioned_signal_is_continuous_and_tracks_a_smooth_input():
    cfg = ConditioningConfig()
    rng = np.random.default_rng(2)
    t_in = np.cumsum(rng.uniform(0.6, 1.4, 600) / 60.0)  # 60 Hz with jitter
    truth = lambda tt: np.sin(2.0 * tt)  # noqa: E731
    c = InputConditioner(cfg, 1e-3)
    u = np.empty(10)
    ys = []
    j = 0
    for k in range(int(t_in[-1] * 1000)):
        tau = t_in[0] + k * 1e-3
        while j < len(t_in) and t_in[j] <= tau:
            c.update(t_in[j], np.full(N_CH, truth(t_in[j])), np.array([1.0, 0, 0, 0]))
            j += 1
        sample_segment(c.segment, tau, u, False)
        ys.append((tau, u[0]))
    ys = np.array(ys)
    steps = np.abs(np.diff(ys[:, 1]))
    # the truth moves at most 2 * 1e-3 per tick; the conditioned signal moves comparably
    assert steps.max() < 0.01
    err = np.abs(ys[200:, 1] - truth(ys[200:, 0]))
    assert err.max() < 0.05


def test_a_dropped_stream_is_held_not_extrapolated_for_ever():
    cfg = ConditioningConfig(max_extrapolation_s=0.1)
    c = InputConditioner(cfg, 1e-3)
    for k in range(30):
        tk = k / 60
        c.update(tk, np.full(N_CH, 3.0 * tk), np.array([1.0, 0, 0, 0]))
    u = np.empty(10)
    sample_segment(c.segment, c.t_last + 0.1, u, False)
    held = u[0]
    sample_segment(c.segment, c.t_last + 10.0, u, False)
    assert u[0] == held
