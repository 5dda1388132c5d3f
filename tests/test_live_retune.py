"""Taking a new config live: no jump in what the platform is commanded to do."""

from __future__ import annotations

import numpy as np

from atlas_cueing.config import default_config
from atlas_cueing.engine import CueingEngine
from atlas_cueing.maneuvers import maneuver

DT = 1e-3


def run_with_change(change, at_s: float = 6.0, name: str = "coordinated_turn"):
    cfg = default_config()
    rec = maneuver(name, duration_s=14.0)
    eng = CueingEngine(cfg)
    rows = []
    j = 0
    for k in range(int(rec.t[-1] / DT)):
        tau = k * DT
        while j < len(rec) and rec.t[j] <= tau + 1e-12:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        if k == int(at_s / DT):
            eng.reconfigure(change(cfg))
        rows.append(eng.tick(tau).copy())
    return cfg, rows


def gains(cfg):
    c = cfg.cueing
    return cfg.model_copy(update={"cueing": c.model_copy(update={
        "translational": c.translational.model_copy(update={"gain": [0.3, 0.9, 0.2], "hp_wn_rad_s": [1.5, 0.5, 2.0]}),
        "rotational": c.rotational.model_copy(update={"hp_wn_rad_s": [2.0, 0.4, 1.5]}),
        "tilt": c.tilt.model_copy(update={"lp_wn_rad_s": 0.7}),
    })})


def test_retuning_every_washout_filter_mid_turn_makes_no_jump():
    cfg, rows = run_with_change(gains)
    _, ref = run_with_change(lambda c: c)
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
    _, ref = run_with_change(lambda c: c)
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
