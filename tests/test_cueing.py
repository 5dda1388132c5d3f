"""What the pilot feels and what the machine does, manoeuvre by manoeuvre."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from atlas_cueing.config import PlatformConfig, default_config
from atlas_cueing.engine import CueingEngine, VehicleRecording, replay, stream
from atlas_cueing.frames import G0, euler_from_quaternion, rotation_matrix
from atlas_cueing.kinematics import geometry_from_config, sphere_rate
from atlas_cueing.maneuvers import MANEUVERS, maneuver
from atlas_cueing.perception import cockpit_signals
from atlas_cueing.washout import C_A, C_OM, C_P, C_Q, C_V, C_WHEELS

MODES = ("classical", "unlimited", "attitude")
DT = 1e-3


def cfg_for(mode: str, **cueing) -> PlatformConfig:
    c = default_config()
    return c.model_copy(update={"cueing": c.cueing.model_copy(update={"mode": mode, **cueing})})


@cache
def run(mode: str, name: str) -> np.ndarray:
    return replay(cfg_for(mode), maneuver(name))


def col(out: np.ndarray, c: int, n: int = 3) -> np.ndarray:
    return out[:, 1 + c:1 + c + n]


def at(out: np.ndarray, t: float) -> np.ndarray:
    return out[round((t - out[0, 0]) / DT)]


def tilt_deg(out: np.ndarray) -> np.ndarray:
    """Angle between the cockpit's z axis and W's z axis [deg] (0 level, 180 inverted)."""
    R = rotation_matrix(col(out, C_Q, 4))
    return np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))


# -- rest ---------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_at_rest_the_platform_stays_home_without_drift(mode):
    out = replay(cfg_for(mode), maneuver("rest", duration_s=600.0))
    assert np.all(col(out, C_P) == 0.0) and np.all(col(out, C_V) == 0.0)
    np.testing.assert_array_equal(col(out, C_Q, 4), np.tile([1.0, 0, 0, 0], (len(out), 1)))
    assert np.all(out[:, 1 + C_WHEELS:] == 0.0)


# -- surge step ---------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["unlimited", "classical"])
def test_surge_step_pitches_to_atan_03_within_the_tilt_rate_limit(mode):
    out = run(mode, "surge_step")
    pitch = np.degrees(euler_from_quaternion(col(out, C_Q, 4))[:, 1])
    steady = pitch[(out[:, 0] > 15) & (out[:, 0] < 22)]
    # unlimited aligns the cockpit with the specific force: atan(0.3) = 16.70 deg; the
    # small-angle baseline uses asin(f_x / g) = 17.46 deg, as a hexapod's would
    expected = math.atan(0.3) if mode == "unlimited" else math.asin(0.3)
    assert steady.mean() == pytest.approx(math.degrees(expected), abs=0.1)
    # nose up for forward acceleration, no faster than 3 deg/s once the onset has passed
    if mode == "classical":
        tilt_rate = np.abs(np.diff(pitch)) / DT
        assert tilt_rate.max() <= 3.0 * 1.0001 + 0.6  # tilt <= 3 deg/s, plus the high-passed pitch of 0 rate
    rate = np.abs(np.diff(tilt_deg(out))) / DT
    assert rate.max() <= 3.0 * 1.0001


def test_surge_step_steady_cue_points_along_the_vehicle_specific_force():
    out = run("unlimited", "surge_step")
    ck = cockpit_signals(out)
    k = (out[:, 0] > 16) & (out[:, 0] < 22)
    f_vehicle = np.array([0.3 * G0, 0.0, -G0])
    cosang = ck.f[k] @ f_vehicle / (np.linalg.norm(ck.f[k], axis=1) * np.linalg.norm(f_vehicle))
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 1.0


@pytest.mark.parametrize("mode", MODES)
def test_after_the_surge_step_everything_returns_home(mode):
    out = run(mode, "surge_step")
    end = at(out, 50.0)
    assert np.abs(end[1 + C_P:1 + C_P + 3]).max() < 0.03
    assert np.abs(end[1 + C_V:1 + C_V + 3]).max() < 0.02
    assert tilt_deg(out)[-1] < 0.05


# -- coordinated turn ----------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["unlimited", "classical"])
def test_coordinated_turn_gives_no_sustained_lateral_cue(mode):
    out = run(mode, "coordinated_turn")
    ck = cockpit_signals(out)
    hold = (out[:, 0] > 12) & (out[:, 0] < 35)
    assert np.abs(ck.f[hold, 1]).max() < 0.1  # m/s^2, 1 % of g
    assert tilt_deg(out)[hold].max() < 1.0  # the cockpit stays level: lift is "down" in a turn


# -- yaw spin ------------------------------------------------------------------------------


def test_unlimited_keeps_spinning_at_the_vehicle_rate_with_steady_wheel_speeds():
    out = run("unlimited", "yaw_spin")
    hold = (out[:, 0] > 8) & (out[:, 0] < 35)
    Om = col(out, C_OM)[hold]
    np.testing.assert_allclose(Om[:, 2], 1.5, atol=1e-6)
    np.testing.assert_allclose(Om[:, :2], 0.0, atol=1e-9)
    wheels = out[hold, 1 + C_WHEELS:]
    assert np.ptp(wheels, axis=0).max() < 1e-6
    # and those wheel speeds are the exact inverse kinematics of the yaw rate
    g = geometry_from_config(default_config().geometry)
    np.testing.assert_allclose(sphere_rate(g, wheels[0]).Omega, [0, 0, 1.5], atol=1e-9)


def test_classical_washes_the_spin_out():
    out = run("classical", "yaw_spin")
    Om_z = col(out, C_OM)[:, 2]
    assert np.abs(Om_z[(out[:, 0] > 25) & (out[:, 0] < 35)]).max() < 0.01
    assert abs(euler_from_quaternion(col(out, C_Q, 4)[-1])[2]) < math.radians(2)


# -- negative g, rolls and loops --------------------------------------------------------------


def test_sustained_negative_g_unlimited_ends_inverted():
    out = run("unlimited", "negative_g")
    assert tilt_deg(out)[-1] > 179.0
    f_end = cockpit_signals(out).f[-1]
    np.testing.assert_allclose(f_end, [0, 0, G0], atol=0.05)  # the pilot hangs in the straps


def test_sustained_negative_g_classical_cannot_invert():
    out = run("classical", "negative_g")
    assert tilt_deg(out).max() < 45.0
    assert cockpit_signals(out).f[-1, 2] < -0.9 * G0


def test_unlimited_aileron_roll_does_not_hang_the_pilot_upside_down():
    """A 1 g roll: the vehicle's pilot stays pressed into the seat; so must ours."""
    out = run("unlimited", "aileron_roll")
    ck = cockpit_signals(out)
    assert ck.f[:, 2].max() < 0.0  # never a sustained hang in the straps
    assert tilt_deg(out).max() < 90.0
    # the roll onset is still cued: a roll rate above the canal threshold early in the
    # manoeuvre (a smooth onset of this 1 g roll, 0 to 2.5 rad/s in 2.5 s, through the
    # default's short onset high-pass: about p_dot / b, b ~ 17 rad/s, docs/cueing.md)
    th = math.radians(default_config().perception.canal.threshold_deg_s)
    assert np.abs(col(out, C_OM)[:, 0]).max() > 1.5 * th


def test_attitude_mode_follows_the_vehicle_one_to_one():
    rec = maneuver("loop")
    out = run("attitude", "loop")
    q_v = np.array([np.interp(out[:, 0], rec.t, rec.q_NB[:, i]) for i in range(4)]).T
    q_v /= np.linalg.norm(q_v, axis=1, keepdims=True)
    dots = np.abs(np.sum(q_v * col(out, C_Q, 4), axis=1))
    assert np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max() < 1.0


# -- the machine: limits, kinematics ------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", list(MANEUVERS))
def test_gantry_limits_are_never_crossed(mode, name):
    out = run(mode, name)
    lim = default_config().gantry.limits
    for i in range(3):
        assert np.abs(col(out, C_P)[:, i]).max() <= lim.position_m[i]
        assert np.abs(col(out, C_V)[:, i]).max() <= lim.velocity_m_s[i] * (1 + 1e-9)
        a = col(out, C_A)[:, i]
        assert np.abs(a).max() <= lim.acceleration_m_s2[i] * (1 + 1e-9)
        assert np.abs(np.diff(a)).max() <= lim.jerk_m_s3[i] * DT * (1 + 1e-9)
        # position, velocity and acceleration are one consistent motion (no clip that
        # leaves velocity behind): p_{k+1} = p_k + v_k dt + a_{k+1} dt^2 / 2
        p, v = col(out, C_P)[:, i], col(out, C_V)[:, i]
        np.testing.assert_allclose(p[1:], p[:-1] + v[:-1] * DT + 0.5 * a[1:] * DT**2, atol=1e-12)


@pytest.mark.parametrize("mode", MODES)
def test_sphere_rate_integrates_to_the_commanded_attitude_and_wheels_satisfy_no_slip(mode):
    out = run(mode, "loop")
    q = col(out, C_Q, 4)
    Om = col(out, C_OM)
    g = geometry_from_config(default_config().geometry)
    # wheel speeds are the exact no-slip inverse of Omega (a projection per wheel)
    np.testing.assert_allclose(out[:, 1 + C_WHEELS:], Om @ g.G.T, atol=1e-9)
    # exp(Omega dt) q_k = q_{k+1}: integrating the commanded rate reproduces the attitude
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
    step = Rotation.from_rotvec(Om[1:] * DT) * R[:-1]
    assert (step.inv() * R[1:]).magnitude().max() < 1e-9


# -- streaming equals batch, irregular input ---------------------------------------------------


def jittery(rec: VehicleRecording, rate_hz: float, seed: int = 0) -> VehicleRecording:
    """Resample a recording at an irregular ~rate_hz with jitter and dropped samples."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.6, 1.4, int(rec.t[-1] * rate_hz)) / rate_hz)
    t = t[t < rec.t[-1]]
    t = np.delete(t, rng.choice(len(t), size=len(t) // 50, replace=False))  # 2 % dropped
    idx = np.searchsorted(rec.t, t).clip(0, len(rec) - 1)
    return VehicleRecording(t=t, f_B=rec.f_B[idx], w_B=rec.w_B[idx], q_NB=rec.q_NB[idx])


@pytest.mark.parametrize("mode", MODES)
def test_streaming_equals_batch(mode):
    rec = jittery(maneuver("coordinated_turn", duration_s=20.0), 60.0)
    a = replay(cfg_for(mode), rec)
    b = stream(cfg_for(mode), rec)
    assert a.shape == b.shape
    assert np.max(np.abs(a - b)) <= 1e-9


def test_irregular_60hz_input_gives_smooth_commands_at_the_control_rate():
    base = maneuver("surge_step", rate_hz=1000.0, duration_s=30.0)
    rec = jittery(base, 60.0, seed=3)
    out = replay(cfg_for("unlimited"), rec)
    assert np.allclose(np.diff(out[:, 0]), DT)
    # the commanded sphere rate is continuous tick to tick: no steps at each 60 Hz sample
    dOm = np.abs(np.diff(col(out, C_OM), axis=0)).max()
    assert dOm < 1e-3  # rad/s per tick
    # and the result is close to what a clean 1 kHz input gives
    clean = replay(cfg_for("unlimited"), base)
    n = min(len(out), len(clean))
    assert np.abs(col(out, C_P)[:n] - col(clean, C_P)[:n]).max() < 0.02


def test_a_bad_rate_limit_would_show():
    """The tilt-rate limit is a rate: halving it halves the tilt reached after 2 s."""
    o3 = replay(cfg_for("unlimited"), maneuver("surge_step"))
    c = cfg_for("unlimited")
    half = 0.5 * c.cueing.tilt.rate_limit_deg_s
    c = c.model_copy(update={"cueing": c.cueing.model_copy(update={
        "tilt": c.cueing.tilt.model_copy(update={"rate_limit_deg_s": half})})})
    o15 = replay(c, maneuver("surge_step"))
    # 2 s after the step, beyond the high-passed onset: tilt ~ rate * time
    assert tilt_deg(o3)[int(5.0 / DT)] == pytest.approx(2 * tilt_deg(o15)[int(5.0 / DT)], rel=0.1)


def test_engine_tick_is_the_command_of_the_replay():
    cfg = cfg_for("unlimited")
    rec = maneuver("aileron_roll", duration_s=5.0)
    eng = CueingEngine(cfg)
    eng.push(rec.t[0], rec.f_B[0], rec.w_B[0], rec.q_NB[0])
    row = eng.tick(0.0).copy()
    assert row.shape == (C_WHEELS + 3,)
    np.testing.assert_array_equal(row, replay(cfg, rec)[0, 1:])
    assert eng.clamp_count == 0
