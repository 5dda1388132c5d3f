"""The perception-based tuner searches inside the machine envelope and never makes it worse."""

from __future__ import annotations

from atlas_cueing.config import default_config
from atlas_cueing.envelope import default_envelope, envelope_problems, parse_envelope
from atlas_cueing.maneuvers import maneuver
from atlas_cueing.tune import TUNED, params_of, search_box, tune, with_params


def _narrow_envelope():
    data = default_envelope().model_dump(mode="json")
    data["ranges"]["cueing.tilt.compensation_gain"] = {"min": 0.0, "max": 0.3}
    data["ranges"]["cueing.rotational.hp_zeta"] = {"min": 0.1, "max": 1.2}
    return parse_envelope(data)


def test_search_box_lies_inside_the_envelope_and_round_trips():
    env = _narrow_envelope()
    box = search_box(env)
    for (field, _, _, _, _), (lo, hi) in zip(TUNED, box, strict=True):
        r = env.ranges[field]
        assert r.min <= lo <= hi <= r.max, field
    cfg = default_config()
    x = params_of(cfg, search_box(default_envelope()))
    back = with_params(cfg, x, search_box(default_envelope()))
    assert back.cueing.translational.gain == cfg.cueing.translational.gain
    # the corners of the box are configs the envelope accepts
    for corner in (0.0, 1.0):
        c = with_params(cfg, [corner] * len(TUNED), box)
        assert envelope_problems(c, env) == []


def test_a_short_tuning_run_keeps_the_envelope_and_does_not_get_worse():
    env = _narrow_envelope()
    rec = maneuver("coordinated_turn", rate_hz=60.0, duration_s=14.0)
    res = tune(default_config(), [rec], env, max_evaluations=8, tune_hz=100.0)
    assert res.cost_after <= res.cost_before
    assert envelope_problems(res.config, env) == []
    assert res.config.cueing.tilt.compensation_gain <= 0.3
    assert max(res.config.cueing.rotational.hp_zeta) <= 1.2
    assert res.config.cueing.mode == "unlimited"


def test_a_judging_flight_is_recorded_from_jsbsim(tmp_path):
    """The first seconds of the judging flight: trimmed level flight, 1 g along body z."""
    import numpy as np

    from atlas_cueing.flights import fly
    from atlas_cueing.frames import G0

    rec = fly("c172x", duration_s=4.0)
    assert len(rec) == 480 and np.all(np.diff(rec.t) > 0)
    np.testing.assert_allclose(np.diff(rec.t), 1 / 120.0, rtol=1e-6)
    assert np.abs(np.linalg.norm(rec.f_B, axis=1) - G0).max() < 0.1 * G0
    assert rec.f_B[:, 2].max() < -0.9 * G0


def test_a_flight_keeps_the_jsbsim_properties_it_is_asked_for():
    """A roll-in to 30 deg left: the aileron the autopilot commands is kept sample by sample
    (full left stick at first: 2 x 0.52 rad of bank error), and the roll acceleration kept
    with it integrates to the recorded roll rate."""
    import numpy as np

    from atlas_cueing.flights import Leg, fly

    props = {"fcs/aileron-cmd-norm": np.empty(0), "accelerations/pdot-rad_sec2": np.empty(0)}
    rec = fly("c172x", script=(Leg(3.0, bank_deg=-30.0),), properties=props)
    ail, pdot = props["fcs/aileron-cmd-norm"], props["accelerations/pdot-rad_sec2"]
    assert ail.shape == pdot.shape == (len(rec),)
    assert np.all(ail[:8] == -1.0) and np.all(np.abs(ail) <= 1.0)
    p = rec.w_B[:, 0]
    assert p.min() < -0.2  # it rolls left
    # the sample's p_dot is the one JSBSim steps p with: p[k + 1] = p[k] + p_dot[k] dt
    np.testing.assert_allclose(np.diff(p), pdot[:-1] / 120.0, atol=1e-3 * np.abs(np.diff(p)).max())
