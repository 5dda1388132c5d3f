"""The roll-cue study tool (tools/roll_cue_bound.py): its predictors and its bound.

docs/cueing.md ("What a causal cue can reach") rests on two properties of the tool: the
whole-flight optimum bounds what any planner could do, and a predictor plugs into the
receding-horizon planner in place of the held rate. Both are checked here on a manoeuvre,
against the tool's own other path, not against a number it printed."""

from __future__ import annotations

import numpy as np
import pytest

from atlas_cueing.frames import G0
from atlas_cueing.maneuvers import maneuver
from tools import roll_cue_bound as rcb


@pytest.fixture(scope="module")
def roll() -> rcb.Problem:
    return rcb.problem_of(maneuver("aileron_roll", duration_s=12.0), "roll")


def cost(pr: rcb.Problem, r: dict, lam: float) -> float:
    """The planners' cost without its small gantry and input terms, over the whole run."""
    return len(pr.t) * (r["rate_error_rms"] ** 2 + lam * (r["force_error_rms"] / (0.4 * G0)) ** 2)


def test_a_rate_that_never_decays_is_the_held_rate(roll):
    """The decay predictor with an endless time constant predicts what the planner without
    a predictor holds: the two runs, by their two paths, agree."""
    held = rcb.receding(roll, 10.0, 0.01, 2.0, 0.0)
    endless = rcb.receding(roll, 10.0, 0.01, 2.0, 0.0, rcb.decay_predictor(roll, 1e12))
    assert held["rate_error_rms"] == pytest.approx(endless["rate_error_rms"], rel=1e-4)
    assert held["force_error_rms"] == pytest.approx(endless["force_error_rms"], rel=1e-4, abs=1e-9)
    # a real roll cue is given: the planner tilts, and less than the vehicle rolls
    assert 0.0 < held["max_tilt_deg"] < 90.0


def test_the_whole_flight_optimum_costs_no_more_than_any_causal_planner(roll):
    """Every causal run (inside 95 % of the limits, from rest) is a motion the optimum could
    have chosen: its cost bounds theirs from below, whatever they knew in advance."""
    lam = 10.0
    opt = rcb.optimum(roll, lam, 0.0)
    assert opt["status"] in ("solved", "solved inaccurate")
    runs = [rcb.receding(roll, lam, 0.01, 2.0, 0.5),
            rcb.receding(roll, lam, 0.01, 2.0, 0.0, rcb.decay_predictor(roll, 0.5))]
    for r in runs:
        assert cost(roll, opt, lam) <= cost(roll, r, lam) * (1 + 1e-3)
    # and the optimum does give a roll cue: less rate error than giving none
    assert opt["rate_error_rms"] < roll.no_cue
    assert opt["max_excursion_m"] <= roll.limits[0] * (1 + 1e-3)


def test_the_decay_predictor_predicts_a_decay():
    pr = rcb.Problem(t=np.arange(3) * rcb.DT, p=np.array([0.4, 0.2, 0.0]), fv=np.zeros(3), no_cue=1.0, f_hat=4.0,
                     Ad=np.eye(1), Bu=np.zeros((1, 2)), Ed=np.zeros((1, 2)), Cw=np.zeros(1), Cf=np.zeros(1),
                     limits=np.ones(4))
    got = rcb.decay_predictor(pr, 0.5)(0, 5)
    np.testing.assert_allclose(got, 0.4 * np.exp(-np.arange(5) * rcb.DT / 0.5))
