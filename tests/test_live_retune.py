"""Taking a new config live: no jump in what the platform is commanded to do, and a retune
to the very same config changes nothing at all.

Every reference here is a run that never retunes (a reference that retunes too cannot see
a retune defect)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from atlas_cueing.config import default_config
from atlas_cueing.engine import CueingEngine, replay
from atlas_cueing.maneuvers import MANEUVERS, maneuver

DT = 1e-3


def stream(cfg, rec, changes=None):
    """The streaming engine over a recording; ``changes`` maps tick -> config to retune to."""
    eng = CueingEngine(cfg)
    changes = changes or {}
    rows = []
    j = 0
    for k in range(int(rec.t[-1] / DT)):
        tau = k * DT
        while j < len(rec) and rec.t[j] <= tau + 1e-12:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        if k in changes:
            eng.reconfigure(changes[k])
        rows.append(eng.tick(tau).copy())
    return rows


def run_with_change(change, at_s: float = 6.0, name: str = "coordinated_turn"):
    cfg = default_config()
    rec = maneuver(name, duration_s=14.0)
    if change is None:
        return cfg, never_retuned(name)
    return cfg, stream(cfg, rec, {int(at_s / DT): change(cfg)})


@cache
def never_retuned(name: str) -> tuple[np.ndarray, ...]:
    """The run of the default config that never retunes (the same for every test that asks:
    computed once a worker; a tuple of read-only rows, so that no test can change it)."""
    rows = stream(default_config(), maneuver(name, duration_s=14.0))
    for r in rows:
        r.flags.writeable = False
    return tuple(rows)


def with_mode(cfg, mode):
    c = cfg.model_copy(deep=True)
    c.cueing.mode = mode
    return c


@pytest.mark.parametrize("mode", ["classical", "unlimited", "attitude"])
def test_a_retune_to_the_same_config_at_many_instants_equals_the_never_retuned_run(mode):
    """The reproduction of a live retune that diverged (peak |Omega| 0.08 -> 47.8 rad/s
    within a second of a retune to the same config mid-turn): now bit for bit the same."""
    cfg = with_mode(default_config(), mode)
    for name in MANEUVERS:
        rec = maneuver(name, duration_s=min(MANEUVERS[name][1], 4.0))
        n = int(rec.t[-1] / DT)
        ref = np.array(stream(cfg, rec))
        got = np.array(stream(cfg, rec, {k: cfg.model_copy(deep=True) for k in range(1, n, 397)}))
        assert np.array_equal(got, ref), f"{name}: max difference {np.abs(got - ref).max():.3g}"


def gains(cfg):
    c = cfg.cueing
    return cfg.model_copy(update={"cueing": c.model_copy(update={
        "translational": c.translational.model_copy(update={"gain": [0.3, 0.9, 0.2], "hp_wn_rad_s": [1.5, 0.5, 2.0]}),
        "rotational": c.rotational.model_copy(update={"hp_wn_rad_s": [2.0, 0.4, 1.5]}),
        "tilt": c.tilt.model_copy(update={"lp_wn_rad_s": 0.7}),
    })})


def test_retuning_every_washout_filter_mid_turn_makes_no_jump():
    cfg, rows = run_with_change(gains)
    _, ref = run_with_change(None)
    rows, ref = np.array(rows), np.array(ref)
    k = int(6.0 / DT)
    lim = cfg.gantry.limits
    a = rows[:, 6:9]
    assert np.all(np.abs(np.diff(a, axis=0)) <= np.array(lim.jerk_m_s3) * DT * (1 + 1e-9))
    Om = rows[:, 13:16]
    # the sphere rate is continuous across the change: no bigger step than the turn itself makes
    step_at_change = np.abs(Om[k + 1] - Om[k - 1]).max()
    typical = np.abs(np.diff(ref[:, 13:16], axis=0))[k - 50:k + 50].max()
    assert step_at_change < 3 * typical + 1e-9
    # and the change does take effect
    assert np.abs(rows[-1] - ref[-1]).max() > 1e-3


def test_a_new_geometry_changes_the_wheel_speeds_not_the_sphere_motion():
    def four_wheels(cfg):
        from atlas_cueing.config import load_config
        from tests.conftest import ROOT

        return cfg.model_copy(update={"geometry": load_config(ROOT / "configs/examples/mecanum-4.yaml").geometry})

    _, rows = run_with_change(four_wheels, at_s=6.0)
    _, ref = run_with_change(None)
    k = int(6.0 / DT)
    assert {len(r) for r in rows[:k]} == {19 + 3} and {len(r) for r in rows[k:]} == {19 + 4}
    motion = np.array([r[:19] for r in rows])
    np.testing.assert_allclose(motion, np.array([r[:19] for r in ref]), atol=1e-12)  # the washout does not care
    from atlas_cueing.kinematics import geometry_from_config, sphere_rate

    g = geometry_from_config(four_wheels(default_config()).geometry)
    last = rows[-1]
    np.testing.assert_allclose(sphere_rate(g, last[19:]).Omega, last[13:16], atol=1e-9)


def test_preset_resumes_from_a_held_pose_without_a_jump():
    cfg = default_config()
    eng = CueingEngine(cfg)
    q = np.array([np.cos(0.2), 0.0, np.sin(0.2), 0.0])  # pitched 23 deg nose up
    eng.preset(q, [0.3, -0.1, 0.05], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    eng.push(0.0, np.array([0.0, 0.0, -9.80665]), np.zeros(3))
    first = eng.tick(0.0).copy()
    np.testing.assert_allclose(first[0:3], [0.3, -0.1, 0.05], atol=1e-6)
    assert abs(abs(first[9:13] @ q) - 1.0) < 1e-6
    rows = [first] + [eng.tick(k * DT).copy() for k in range(1, 60000)]
    rows = np.array(rows)
    tilt = np.degrees(2 * np.arccos(np.clip(np.abs(rows[:, 9]), -1, 1)))
    assert np.abs(np.diff(tilt)).max() <= 3.0 * DT * 1.001  # back to level at the tilt-rate limit
    assert tilt[-1] < 0.1 and np.abs(rows[-1, 0:3]).max() < 0.05  # level and home again


def different(cfg):
    c = cfg.model_copy(deep=True)
    c.cueing.tilt.gain = 0.5
    c.cueing.rotational.gain = [0.5, 0.7, 0.9]
    c.cueing.rotational.hp_wn_rad_s = [2.0, 0.5, 1.5]
    c.cueing.translational.gain = [0.3, 0.8, 0.4]
    c.cueing.translational.hp_wn_rad_s = [1.5, 0.5, 2.0]
    return c


@pytest.mark.parametrize("mode", ["classical", "unlimited", "attitude"])
def test_a_retune_to_a_different_config_stays_bounded_and_converges_to_the_new_design(mode):
    """Retuned mid-manoeuvre, the run stays within the limits, and once the blend is over
    and the transient has washed out it follows what a run that always had the new config
    does (both wash out to the same rest)."""
    cfg = with_mode(default_config(), mode)
    new = with_mode(different(default_config()), mode)
    lim = cfg.gantry.limits
    # convergence is judged on the manoeuvres that settle (a sustained turn keeps the gantry
    # on its stroke ends, where the limiter's timing decides, and held inverted flight at a
    # tilt gain of 0.5 asks for no direction at all: those are judged for bounds only)
    for name in ("aileron_roll", "surge_step", "loop", "coordinated_turn", "negative_g"):
        rec = maneuver(name, duration_s=40.0)
        rows = np.array(stream(cfg, rec, {3000: new}))
        # the runs that never retune by the batch replay (another code path; it equals the
        # streaming engine to 1e-9: tests/test_cueing.py::test_streaming_equals_batch)
        ref_new = replay(new, rec)[:len(rows), 1:]
        assert np.isfinite(rows).all() and ref_new.shape == rows.shape
        assert np.all(np.abs(rows[:, 0:3]) <= np.array(lim.position_m) * (1 + 1e-9))
        ref_old = replay(cfg, rec)[:len(rows), 1:]
        peak = max(np.abs(ref_new[:, 13:16]).max(), np.abs(ref_old[:, 13:16]).max())
        assert np.abs(rows[:, 13:16]).max() <= 1.5 * peak + 0.05, name  # no worse than either design
        if name in ("coordinated_turn", "negative_g"):
            continue
        # converged: 37 s later (seven time constants of the slowest filter, 1 / 0.2 rad/s)
        # the last second equals the new design's own run to within 5 % of the motion's size:
        # the gantry and the sphere's rate, judged free of heading (the heading may differ for good:
        # yaw about the vertical is followed, not washed out, in the unlimited mode)
        def judged(r):  # heading-free: vertical components, horizontal magnitudes, |Omega|
            n = np.linalg.norm
            return np.column_stack([r[:, 2], r[:, 5], r[:, 8], n(r[:, 0:2], axis=1), n(r[:, 3:5], axis=1),
                                    n(r[:, 6:8], axis=1), n(r[:, 13:16], axis=1)])

        scale = np.abs(judged(ref_new)).max(axis=0) + 1e-3
        err = np.abs(judged(rows)[-1000:] - judged(ref_new)[-1000:]).max(axis=0) / scale
        assert err.max() < 0.05, f"{name}: {err.max():.3f}"


@cache
def never_retuned_peak_rate(mode: str, name: str) -> float:
    """The peak sphere rate of a 9 s run in one mode that never retunes (each of the six mode
    pairs below asks for two of these: computed once a worker, not twice a pair)."""
    rec = maneuver(name, duration_s=9.0)
    return float(np.abs(np.array(stream(with_mode(default_config(), mode), rec))[:, 13:16]).max())


@pytest.mark.parametrize(("old", "new"), [("unlimited", "classical"), ("classical", "attitude"),
                                          ("unlimited", "attitude"), ("attitude", "unlimited"),
                                          ("classical", "unlimited"), ("attitude", "classical"),
                                          ("unlimited", "mpc"), ("mpc", "unlimited")])
def test_a_live_change_of_mode_mid_manoeuvre_starts_the_new_mode_from_the_present_attitude(old, new):
    """The reproduction: unlimited -> classical mid-turn commanded 202 rad/s, classical ->
    attitude 580 rad/s (the new mode started from its own idea of the attitude). Now the
    attitude is continuous across the switch and the sphere rate no more than the two modes
    ask of it on their own."""
    cfg_old, cfg_new = with_mode(default_config(), old), with_mode(default_config(), new)
    for name in ("coordinated_turn", "aileron_roll"):
        rec = maneuver(name, duration_s=9.0)
        rows = np.array(stream(cfg_old, rec, {6000: cfg_new}))
        peak = max(never_retuned_peak_rate(mode, name) for mode in (old, new))
        assert np.isfinite(rows).all()
        assert np.abs(rows[:, 13:16]).max() <= 1.2 * peak + 0.05, name
        q = rows[:, 9:13]
        turn = 2 * np.degrees(np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1)))
        assert turn[5990:6010].max() < 0.2, name  # deg in one tick: no jump of attitude
