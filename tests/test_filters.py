"""Discretised washout filters against their continuous designs and independent runners."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy import signal

from atlas_cueing import filters as flt
from atlas_cueing.config import default_config
from atlas_cueing.washout import design

DT = 1e-3


def bank_filter(f: flt.DiscreteFilter, u: np.ndarray, u0: float | None = None) -> np.ndarray:
    b, a = f.padded()
    B, A = b[None, :], a[None, :]
    z = np.zeros((1, flt.MAX_ORDER))
    if u0 is not None:
        flt.tdf2_steady(B, A, z, 0, u0, f.dc_gain * u0)
    return np.array([flt.tdf2_step(B, A, z, 0, float(x)) for x in u])


@pytest.fixture(scope="module")
def washout_filters() -> dict[str, flt.DiscreteFilter]:
    return design(default_config()).filters


def test_every_washout_filter_matches_its_continuous_design_below_a_quarter_of_fs(washout_filters):
    w = np.logspace(-2, math.log10(2 * math.pi * 0.25 / DT), 400)
    for name, f in washout_filters.items():
        hc = np.squeeze(f.continuous.frequency_response(w).complex)
        hd = f.frequency_response(w)
        # Tustin warps frequency by (2/T) tan(wT/2); the error is relative to the response
        # plus a floor where the response itself is tiny.
        # Up to fs/4 Tustin's warp reaches 27 % in frequency, a few % in response where the
        # design rolls off; well inside the band the match is close.
        err = np.abs(hd - hc) / (np.abs(hc) + 1e-3)
        assert err.max() < 0.1, f"{name}: worst relative error {err.max():.3g}"
        # Below fs/40 the floor is the round-off of the coefficients: a 3rd-order section
        # whose poles lie within w T ~ 2e-4 of z = 1 carries ~eps / (w T)^3 ~ 1e-5 of
        # absolute error where its response is tiny (a high-pass far below its corner).
        inner = w < 0.025 * 2 * math.pi / DT
        err_in = np.abs(hd - hc) / (np.abs(hc) + 1e-2)
        assert err_in[inner].max() < 5e-3, f"{name}: relative error {err_in[inner].max():.3g} below fs/40"


def test_tustin_prewarp_is_exact_at_the_natural_frequency():
    for wn in (0.2, 0.8, 2.0, 10.0):
        f = flt.discretise(flt.highpass2(wn, 1.0), 1 / 60, "tustin", wn)  # a coarse rate shows the warp
        hc = complex(f.continuous(1j * wn))
        assert f.frequency_response(np.array([wn]))[0] == pytest.approx(hc, abs=1e-9)
        plain = flt.discretise(flt.highpass2(wn, 1.0), 1 / 60, "tustin", None)
        if wn >= 2.0:
            assert abs(plain.frequency_response(np.array([wn]))[0] - hc) > 1e-5


def test_compiled_step_equals_scipy_lfilter_and_python_control(washout_filters):
    rng = np.random.default_rng(0)
    u = np.cumsum(rng.normal(size=3000)) * 0.01
    t = np.arange(len(u)) * DT
    for name in ("translational_pos_x", "translational_acc_z", "tilt_lp_y", "rotational_rate_yaw"):
        f = washout_filters[name]
        y_tick = bank_filter(f, u)
        scale = max(1.0, float(np.max(np.abs(y_tick))))
        np.testing.assert_allclose(y_tick, signal.lfilter(f.b, f.a, u), atol=1e-9 * scale)
        # python-control simulates through a state-space realisation, which for 3rd-order
        # filters with poles at 0.998 carries ~1e-8 of round-off; 2nd order agrees to 1e-9.
        dsys = control.tf(f.b, f.a, DT)
        y_ctrl = control.forced_response(dsys, T=t, U=u).outputs
        tol = 1e-9 if f.order <= 2 else 1e-6
        np.testing.assert_allclose(y_tick, np.squeeze(y_ctrl), atol=tol * scale)


def test_discrete_step_response_follows_the_continuous_one(washout_filters):
    t = np.arange(0, 20, DT)
    u = np.ones_like(t)
    for name in ("translational_acc_x", "translational_pos_y", "tilt_lp_x"):
        f = washout_filters[name]
        yc = np.squeeze(control.forced_response(f.continuous, T=t, U=u).outputs)
        yd = f.filter(u)
        # Tustin averages over the sample: its step response starts off by the initial
        # slope times half a sample, |y'(0+)| T / 2 = T / 2 * sum of the pole magnitudes
        # for a high-pass (y(0+) = 1), beside 1e-3 of the rest
        poles = np.abs(np.asarray(control.poles(f.continuous)))
        tol = 1e-3 + 0.5 * DT * poles.sum()
        assert np.max(np.abs(yd - yc)) < tol * max(1.0, np.max(np.abs(yc))), (name, np.max(np.abs(yd - yc)), tol)


def test_steady_state_initialisation_has_no_transient(washout_filters):
    for f in washout_filters.values():
        y = bank_filter(f, np.full(500, 3.7), u0=3.7)
        # Direct-form coefficients of a 3rd-order washout at 1 kHz carry a DC residue of
        # ~1e-6 (poles at 0.998); the start is exact, the drift stays below 1e-6 of u.
        np.testing.assert_allclose(y, 3.7 * f.dc_gain, atol=3.7e-6)


def test_translational_channel_returns_home_under_sustained_acceleration(washout_filters):
    """3rd-order washout: position s/((s^2+2 z w s+w^2)(s+wb)) has zero DC gain."""
    for ax in "xyz":
        f = washout_filters[f"translational_pos_{ax}"]
        y = f.filter(np.ones(120_000))
        assert f.dc_gain == 0.0 and abs(y[-1]) < 1e-3


def test_unstable_design_refused():
    with pytest.raises(ValueError, match="unstable"):
        flt.discretise(control.tf([1.0], [1.0, -1.0]), DT, "tustin", None)


def test_perception_models_have_the_published_shape():
    c = flt.canal(6.1, 0.1, 30.0)
    # mid-band gain 1 (between 1/tL and 1/tS), washes out a sustained rate
    assert abs(complex(c(1j * 1.0))) == pytest.approx(1.0, abs=0.1)
    assert abs(complex(c(1e-4j))) < 1e-3
    o = flt.otolith(0.4, 5.33, 0.66, 13.2)
    assert complex(o(0.0)).real == pytest.approx(0.4)
