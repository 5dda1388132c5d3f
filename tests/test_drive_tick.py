"""The compiled drive tick (``runtime.drive_tick``) against a plain reference.

The reference below is the drive side's sphere step written with numpy on 3-vectors, the
way the algorithm reads (it was the implementation before the tick was compiled). The
compiled tick must agree with it to rounding on random states and commands, flag the same
limiting, and keep the limits it enforces; physics of the whole drive side is judged in
``test_runtime.py`` and ``test_ride_through.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from atlas_cueing.config import default_config
from atlas_cueing.frames import qexp, qmul, qnormalize
from atlas_cueing.runtime.drive_controller import DriveController, DriveState
from atlas_cueing.runtime.drive_tick import ACCEL, JERK, RATE, WHEEL_ACCEL, WHEEL_SPEED, sphere_step


def _clip_norm(x, bound):
    n = float(np.linalg.norm(x))
    return (x * (bound / n), True) if n > bound else (x, False)


def reference_sphere(s: DriveState, Om_c, Omd_c, eff, G, dt):
    """One tick of the sphere, numpy: see ``drive_tick.sphere_step``'s docstring."""
    Vs, As, Js, Ws, Aw = eff[RATE], eff[ACCEL], eff[JERK], eff[WHEEL_SPEED], eff[WHEEL_ACCEL]
    limited = False
    e = Om_c - (s.Omega + Omd_c * dt)
    en = float(np.linalg.norm(e))
    corr = e / dt
    close = math.sqrt(Js * en)
    if en / dt > close:
        corr = corr * (close / (en / dt))
        limited = True
    alpha = Omd_c + corr
    om = float(np.linalg.norm(s.Omega))
    if om > 1e-12:
        r = s.Omega / om
        v_dir = min(Vs, Ws / max(float(np.abs(G @ r).max()), 1e-12))
        margin = v_dir - om
        a_out = float(alpha @ r)
        a_max = min(math.sqrt(Js * margin) if margin > 0 else -math.sqrt(-Js * margin), margin / dt)
        if a_out > a_max:
            alpha = alpha + (a_max - a_out) * r
            limited = True
    d_alpha, lj = _clip_norm(alpha - s.Omega_dot, Js * dt)
    alpha, la = _clip_norm(s.Omega_dot + d_alpha, As)
    wa = float(np.abs(G @ alpha).max())
    if wa > Aw:
        alpha, la = alpha * (Aw / wa), True
    Om = s.Omega + alpha * dt
    scale = min(1.0, max(Vs, om) / max(float(np.linalg.norm(Om)), 1e-300),
                max(Ws, float(np.abs(G @ s.Omega).max())) / max(float(np.abs(G @ Om).max()), 1e-300))
    if scale < 1.0:
        Om = Om * scale
        alpha = (Om - s.Omega) / dt
        limited = True
    q = np.array(qnormalize(qmul(qexp(tuple(Om * dt)), tuple(s.q))))
    exact = np.abs(alpha - Omd_c).max() <= 1e-9 * max(1.0, np.abs(Omd_c).max())
    return Om, alpha, q, limited or lj or la or not exact


def _random_case(rng):
    s = DriveState(p=rng.normal(0, 0.5, 3), v=rng.normal(0, 1, 3), a=rng.normal(0, 3, 3),
                   q=(lambda x: x / np.linalg.norm(x))(rng.normal(size=4)),
                   Omega=rng.normal(0, 2, 3) * rng.choice([0.01, 1.0, 3.0]), Omega_dot=rng.normal(0, 5, 3))
    c = np.concatenate([rng.normal(0, 0.6, 3), rng.normal(0, 1, 3), rng.normal(0, 3, 3),
                        rng.normal(0, 3, 3) * rng.choice([0.1, 1.0, 5.0]), rng.normal(0, 10, 3)])
    return s, c


def test_the_compiled_sphere_step_agrees_with_the_numpy_reference_to_rounding():
    cfg = default_config()
    drv = DriveController(cfg, 1)
    G, dt = drv.lim.G, drv.dt
    rng = np.random.default_rng(7)
    n_limited = 0
    for _ in range(3000):
        s, c = _random_case(rng)
        eff = drv.lim.s_lim * rng.choice([1.0, 1.0, 2.5])  # limits in force above the config's too
        if rng.random() < 0.4:  # a command the sphere can follow exactly: within every limit
            s.Omega *= 0.5 / max(np.abs(G @ s.Omega).max(), 1.0)
            s.Omega_dot *= 0.5 / max(np.abs(G @ s.Omega_dot).max(), 1.0)
            c[12:15] = s.Omega_dot + rng.normal(0, 0.2, 3) * eff[JERK] * dt
            c[9:12] = s.Omega + c[12:15] * dt
        Om_ref, al_ref, q_ref, lim_ref = reference_sphere(s, c[9:12], c[12:15], eff, G, dt)
        q, Om, Omd = s.q.copy(), s.Omega.copy(), s.Omega_dot.copy()
        lim, _clamped = sphere_step(q, Om, Omd, c, eff, G, dt)
        # Omega_dot is a difference over one tick: rounding of Omega (1e-16) / dt
        assert np.abs(Omd - al_ref).max() <= 1e-11 * max(1.0, np.abs(al_ref).max())
        assert np.abs(Om - Om_ref).max() <= 1e-14 * max(1.0, np.abs(Om_ref).max())
        assert np.abs(q - q_ref).max() <= 1e-15
        assert lim == lim_ref
        n_limited += lim
    assert 300 < n_limited < 2900  # both branches exercised


@pytest.mark.parametrize("seed", [1, 2])
def test_a_drive_tick_never_crosses_a_limit_in_force(seed):
    """Whatever the state and the command: the sphere's acceleration and its change, every
    wheel's speed and acceleration, stay within the limits in force after the tick (the
    speed from inside the limit: a state already beyond it only comes down)."""
    cfg = default_config()
    drv = DriveController(cfg, 1)
    L = drv.lim
    rng = np.random.default_rng(seed)
    for _ in range(2000):
        s, c = _random_case(rng)
        s.Omega *= min(1.0, 0.99 * L.sphere_rate / max(np.linalg.norm(s.Omega), 1e-12))
        s.Omega *= min(1.0, 0.99 * L.wheel_speed / max(np.abs(L.G @ s.Omega).max(), 1e-12))
        a0 = s.Omega_dot.copy()
        drv.s = s
        drv.s_eff[:] = L.s_lim
        drv._step(c)
        tol = 1 + 1e-9
        assert np.linalg.norm(s.Omega_dot) <= L.sphere_accel * tol
        if np.linalg.norm(a0) <= L.sphere_accel and np.abs(L.G @ a0).max() <= L.wheel_accel:
            assert np.linalg.norm(s.Omega_dot - a0) <= L.sphere_jerk * drv.dt * tol  # no step of acceleration
        assert np.abs(L.G @ s.Omega_dot).max() <= L.wheel_accel * tol
        assert np.linalg.norm(s.Omega) <= max(drv.s_eff[RATE], L.sphere_rate) * tol
        assert np.abs(L.G @ s.Omega).max() <= max(drv.s_eff[WHEEL_SPEED], L.wheel_speed) * tol
        assert abs(np.linalg.norm(s.q) - 1.0) < 1e-12
        for x in (s.p, s.v, s.a, s.q, s.Omega, s.Omega_dot):
            assert np.isfinite(x).all()


def test_a_drive_state_of_ints_or_lists_is_taken_as_floats():
    """The compiled tick moves the state in place: a state built from ints or lists must not
    truncate (an int array would keep whole radians) nor alias the caller's arrays."""
    p = np.array([0, 0, 0])
    s = DriveState(p=p, v=[0, 0, 0], Omega=(0, 0, 1))
    assert all(x.dtype == np.float64 for x in (s.p, s.v, s.Omega)) and s.p is not p
    drv = DriveController(default_config(), 1, s)
    drv._step(np.array([0.001] * 3 + [0.0] * 12))
    assert 0.0 < np.abs(drv.s.p).max() < 1e-3 and p.tolist() == [0, 0, 0]
