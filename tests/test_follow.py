"""The follow of rotations that turn the specific force with them (``cueing.follow``).

What is checked, and against what:

* a half roll to inverted flight at -1 g is given at the vehicle's rate, the cockpit ends
  inverted with it, and "down" stays where the vehicle's pilot feels it: the cockpit's
  attitude and specific force are computed here with scipy's Rotation from the command row
  and compared with the vehicle's own attitude and force (not the project's code path);
* where the force turns with the body (coordinated turns, an aileron roll at 1 g, a loop)
  or where only turbulence moves it, the follow stays closed: the run is bit for bit the
  run without it;
* its rate, acceleration and jerk stay within its limits (inside the drives') on a
  sustained roll faster than the sphere may turn, and on random input (hypothesis);
* a change of mode, a live retune that turns it off, and a restart in the middle of a roll
  do not step the commanded rate (each against the run that does the same without the
  follow, or against the change taken at once).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal
from scipy.spatial.transform import Rotation

import atlas_cueing.engine as engine_mod
from atlas_cueing.config import PlatformConfig, default_config
from atlas_cueing.engine import CueingEngine, VehicleRecording, replay
from atlas_cueing.frames import G0
from atlas_cueing.maneuvers import coordinated_turn, maneuver
from atlas_cueing.perception import evaluate
from atlas_cueing.washout import (
    C_A,
    C_OM,
    C_P,
    C_Q,
    P_FOL_ACC,
    P_FOL_ACC_BRAKE,
    P_FOL_JERK,
    P_FOL_JERK_BRAKE,
    P_FOL_RATE,
    P_MODE,
    S_FOL_AF,
    S_FOL_K,
    S_FOL_WF,
    design,
    follow_fade_s,
)

DT = 1e-3
CFG = default_config()


def without_follow(cfg: PlatformConfig) -> PlatformConfig:
    c = cfg.model_copy(deep=True)
    c.cueing.follow.enabled = False
    return c


def R_WC(out: np.ndarray) -> Rotation:
    q = out[:, 1 + C_Q:1 + C_Q + 4]
    return Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))


def at_ticks(rec: VehicleRecording, t: np.ndarray) -> np.ndarray:
    """Index of the vehicle sample in force at each control time."""
    return np.clip(np.searchsorted(rec.t, t + 1e-12, side="right") - 1, 0, len(rec) - 1)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.einsum("ki,ki->k", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def run_ticks(rec: VehicleRecording, cfg: PlatformConfig, at_s: float | None = None, action=None,
              seconds: float | None = None):
    """The streaming engine tick by tick: commanded Omega (W) and the follow's state per
    tick; ``action(engine)`` at ``at_s`` (it may return a new engine)."""
    eng = CueingEngine(cfg)
    n = int((seconds if seconds is not None else rec.t[-1]) / DT)
    om, wf, af, ks, mode = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty(n), np.empty(n)
    j = 0
    for k in range(n):
        if at_s is not None and k == round(at_s / DT):
            eng = action(eng) or eng
        while j < len(rec) and rec.t[j] <= k * DT + 1e-12:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        row = eng.tick(k * DT)
        om[k] = row[C_OM:C_OM + 3]
        wf[k], af[k] = eng.st[S_FOL_WF:S_FOL_WF + 3], eng.st[S_FOL_AF:S_FOL_AF + 3]
        ks[k], mode[k] = eng.st[S_FOL_K], eng.design.prm[P_MODE]
    return om, wf, af, ks, mode, eng


def rate_of_change(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(x, axis=0), axis=1) / DT


def world_fixed_roll(p_rad_s: float, seconds: float = 10.0, ramp_s: float = 0.2) -> VehicleRecording:
    """A roll at p from t = 1 s with nothing but gravity on the vehicle (its specific force
    fixed in the world: "up", f_N = (0, 0, -G0)), as a tumble at 0 g acceleration."""
    t = np.arange(0.0, seconds, 1.0 / 120.0)
    p = p_rad_s * np.clip((t - 1.0) / ramp_s, 0.0, 1.0)
    phi = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])
    q = Rotation.from_rotvec(np.column_stack([phi, 0 * phi, 0 * phi]))
    f = q.inv().apply([0.0, 0.0, -G0])
    return VehicleRecording(t, f, np.column_stack([p, 0 * t, 0 * t]), q.as_quat()[:, [3, 0, 1, 2]])


# -- a rotation that turns the force with it: followed ------------------------------------------


def test_a_half_roll_is_given_at_the_vehicles_rate_and_the_cockpit_ends_inverted_with_it():
    rec = maneuver("negative_g", duration_s=15.0)
    out = replay(CFG, rec)
    t = out[:, 0]
    i = at_ticks(rec, t)
    R_NB = Rotation.from_quat(rec.q_NB[i][:, [1, 2, 3, 0]])
    rel = np.degrees((R_WC(out).inv() * R_NB).magnitude())  # cockpit vs vehicle attitude
    # the cockpit's body rate against the vehicle's roll rate p over the roll (2 to 5 s)
    w_C = R_WC(out).inv().apply(out[:, 1 + C_OM:1 + C_OM + 3])
    roll = (t >= 2.0) & (t <= 5.0)
    rms = float(np.sqrt(np.mean((w_C[roll, 0] - rec.w_B[i[roll], 0]) ** 2)))
    # where "down" seems to be: the cockpit's specific force f_C = R_CW (a_W - g_W) against f_B
    f_C = R_WC(out).inv().apply(out[:, 1 + C_A:1 + C_A + 3] - [0.0, 0.0, G0])
    down = angle_deg(f_C, rec.f_B[i])
    # p peaks at 2.1 rad/s; the follow opens once p passes ~1 rad/s (the measure's floor,
    # 0.4 rad/s, keeps turbulence out) and then closes the angle the onset lost: 0.29 rad/s
    # and 18 deg at most on the way (without the follow: 1.28 rad/s, 178 deg)
    assert rms < 0.35, rms
    assert rel.max() < 22.0 and rel[t >= 6.0].max() < 1.0, (rel.max(), rel[t >= 6.0].max())
    assert down.max() < 20.0 and down[t >= 6.0].max() < 1.0, (down.max(), down[t >= 6.0].max())
    # without the follow the sphere turns "up" round at the tilt law's 2 deg/s: after the
    # roll the cockpit is still nearly level, the pilot feels "down" some 90 deg off
    ref = replay(without_follow(CFG), rec)
    f_ref = R_WC(ref).inv().apply(ref[:, 1 + C_A:1 + C_A + 3] - [0.0, 0.0, G0])
    assert angle_deg(f_ref, rec.f_B[i])[t >= 6.0].min() > 60.0


def test_the_half_roll_meets_the_targets_against_classical():
    """Angular RMSE, direction RMSE and false-cue time of the perceived signals, each at most
    half of the classical washout's on the same recording (the judge: ``evaluate``)."""
    rec = maneuver("negative_g", duration_s=30.0)
    classical = CFG.model_copy(deep=True)
    classical.cueing = type(CFG.cueing)(mode="classical")
    cl = evaluate(classical, rec, replay(classical, rec))["summary"]
    for mode in ("unlimited", "mpc"):
        c = CFG.model_copy(deep=True)
        c.cueing.mode = mode
        s = evaluate(c, rec, replay(c, rec))["summary"]
        for key in ("angular_rmse_rad_s", "direction_rmse_deg", "false_cue_s"):
            assert s[key] <= 0.5 * cl[key], (mode, key, s[key], cl[key])


# -- rotations that turn the force with the body, and turbulence: not followed ------------------


@pytest.mark.parametrize("name", ["coordinated_turn", "aileron_roll", "loop", "surge_step", "yaw_spin"])
def test_a_manoeuvre_whose_force_turns_with_the_body_leaves_the_follow_closed(name):
    rec = maneuver(name, duration_s=25.0)
    assert np.array_equal(replay(CFG, rec), replay(without_follow(CFG), rec))


def level_turn_in_turbulence(kind: str, seed: int, force_g: float, rate_rad_s: float,
                             seconds: float = 40.0) -> VehicleRecording:
    """A level turn at 45 deg of bank with turbulence of force_g [g] rms on each axis of the
    specific force and rate_rad_s [rad/s] rms on each body rate, independent: white at the
    120 Hz of the input, or in a band about 0.3 Hz (slow, where an average over the
    measure's half second sees nearly constant signals)."""
    t = np.arange(0.0, seconds, 1.0 / 120.0)
    q, w, f = coordinated_turn(t, bank_deg=45.0)
    rng = np.random.default_rng(seed)
    nf, nw = rng.normal(size=f.shape), rng.normal(size=w.shape)
    if kind == "slow":
        b, a = signal.butter(2, [0.2, 0.45], btype="band", fs=120.0)
        nf, nw = signal.lfilter(b, a, nf, axis=0), signal.lfilter(b, a, nw, axis=0)
    nf, nw = nf / nf.std(axis=0), nw / nw.std(axis=0)
    return VehicleRecording(t, f + force_g * G0 * nf, w + rate_rad_s * nw, q)


@pytest.mark.parametrize("kind", ["white", "slow"])
def test_turbulence_in_a_45_deg_level_turn_does_not_open_the_follow(kind):
    """0.1 g and 0.1 rad/s rms of independent noise, three seeds: the follow's measure never
    opens (the run is bit for bit the run without it)."""
    for seed in range(3):
        rec = level_turn_in_turbulence(kind, seed, 0.1, 0.1)
        assert np.array_equal(replay(CFG, rec), replay(without_follow(CFG), rec)), seed


def test_severe_slow_turbulence_carries_down_little_further_from_the_vehicles():
    """At twice that (0.2 g, 0.2 rad/s rms about 0.3 Hz), chance coherence over half a second
    opens the follow in 2 of 10 seeds. It then turns the sphere with the vehicle's own
    rotation: "down" in the cockpit is at most 6 deg further from the vehicle's than without
    the follow, at any moment, and the perceived errors at most 1.3 times (seed 6: 5.4 deg,
    1.26 times the false-cue time; docs/cueing.md says where stronger noise takes it)."""
    opened = 0
    for seed in range(10):
        rec = level_turn_in_turbulence("slow", seed, 0.2, 0.2)
        runs = [replay(c, rec) for c in (CFG, without_follow(CFG))]
        if np.array_equal(runs[0], runs[1]):
            continue
        opened += 1
        i = at_ticks(rec, runs[0][:, 0])
        down = [angle_deg(R_WC(o).inv().apply(o[:, 1 + C_A:1 + C_A + 3] - [0.0, 0.0, G0]), rec.f_B[i])
                for o in runs]
        assert (down[0] <= down[1] + 6.0).all(), (seed, float((down[0] - down[1]).max()))
        s, r = (evaluate(c, rec, o)["summary"] for c, o in zip((CFG, without_follow(CFG)), runs, strict=True))
        for key in ("angular_rmse_rad_s", "direction_rmse_deg", "false_cue_s"):
            assert s[key] <= 1.3 * r[key] + 1e-9, (seed, key, s[key], r[key])
    assert opened >= 1  # the case is one the follow does open in


def test_a_vehicle_in_free_fall_is_not_followed():
    """A roll at 2 rad/s with a world-fixed force of 0.05 m/s^2 (5 mg: the vehicle's pilot is
    weightless): the force's direction turns exactly as the body does, but there is no
    "down" to keep, and following would swing the cockpit's 1 g round the pilot."""
    t = np.arange(0.0, 10.0, 1.0 / 120.0)
    p = 2.0 * np.clip((t - 1.0) / 0.2, 0.0, 1.0)
    phi = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])
    q = Rotation.from_rotvec(np.column_stack([phi, 0 * phi, 0 * phi]))
    rec = VehicleRecording(t, q.inv().apply([0.0, 0.0, -0.05]), np.column_stack([p, 0 * t, 0 * t]),
                           q.as_quat()[:, [3, 0, 1, 2]])
    assert np.array_equal(replay(CFG, rec), replay(without_follow(CFG), rec))


def test_when_the_force_stops_turning_mid_roll_the_cut_keeps_up_on_it():
    """A roll at 1.5 rad/s whose force is fixed in the world for 2 s (followed), then fixed in
    the body (the pilot pulls to 1 g in the seat) while the roll goes on: the coherence
    and the cut close it (the measure within ~0.3 s here, so a cut widened to 30 deg gives
    about the same), and "up" goes no further from the force than the cut plus what the
    followed rate needs to brake."""
    t = np.arange(0.0, 8.0, 1.0 / 120.0)
    p = 1.5 * np.clip((t - 1.0) / 0.2, 0.0, 1.0) * (t < 6.0)
    phi = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])
    q = Rotation.from_rotvec(np.column_stack([phi, 0 * phi, 0 * phi]))
    f = q.inv().apply([0.0, 0.0, -G0])
    lock = t >= 3.0
    f[lock] = f[np.flatnonzero(lock)[0]]  # from 3 s the force turns with the body
    rec = VehicleRecording(t, f, np.column_stack([p, 0 * t, 0 * t]), q.as_quat()[:, [3, 0, 1, 2]])

    def up_off_force(cfg):
        out = replay(cfg, rec)
        i = at_ticks(rec, out[:, 0])
        d = R_WC(out).inv().apply([0.0, 0.0, -1.0])
        return angle_deg(d, rec.f_B[i] / np.linalg.norm(rec.f_B[i], axis=1)[:, None])[out[:, 0] >= 3.0]

    held = up_off_force(CFG).max()
    # the followed 1.5 rad/s cannot stop at once: braking at A_b it turns on by p^2 / (2 A_b)
    stopping = math.degrees(1.5 ** 2 / (2 * design(CFG).prm[P_FOL_ACC_BRAKE]))
    assert held < CFG.cueing.follow.cut_deg + stopping + 2.0, (held, stopping)
    assert up_off_force(without_follow(CFG)).max() > 60.0  # without it: "up" stays level


def test_the_gantry_is_not_sent_after_the_tilt_laws_lag_while_following():
    """While the follow gives the half roll, the gantry takes the translational demand at its
    own gain (the tilt law's target lags the force by its low-pass: treating that lag as a
    tilt error to cancel sent the lateral axis to its stroke end, 0.95 of 1 m)."""
    out = replay(CFG, maneuver("negative_g", duration_s=30.0))
    assert np.abs(out[:, 1 + C_P + 1]).max() < 0.5 * CFG.gantry.limits.position_m[1]


# -- limits -----------------------------------------------------------------------------------------


def test_the_follows_limits_stay_inside_the_drives():
    d = design(CFG)
    dr = CFG.drives
    assert d.prm[P_FOL_RATE] <= 0.6 * dr.max_sphere_rate_rad_s
    assert d.prm[P_FOL_ACC] <= 0.5 * dr.max_sphere_accel_rad_s2
    assert d.prm[P_FOL_JERK] <= 0.5 * dr.max_sphere_jerk_rad_s3
    slow = CFG.model_copy(deep=True)
    slow.drives.max_sphere_rate_rad_s, slow.drives.max_sphere_accel_rad_s2 = 1.0, 2.0
    d = design(slow)
    assert d.prm[P_FOL_RATE] == pytest.approx(0.6) and d.prm[P_FOL_ACC] == pytest.approx(1.0)


def check_follow_limits(cfg: PlatformConfig, wf: np.ndarray, af: np.ndarray) -> None:
    """|w_f| <= R; its acceleration within A, or the braking share A_b, and its jerk within
    J or J_b (the cap of the acceleration after the jerk can add as much again)."""
    d = design(cfg)
    R = d.prm[P_FOL_RATE]
    A, J = max(d.prm[P_FOL_ACC], d.prm[P_FOL_ACC_BRAKE]), max(d.prm[P_FOL_JERK], d.prm[P_FOL_JERK_BRAKE])
    assert np.isfinite(wf).all() and np.isfinite(af).all()
    assert np.linalg.norm(wf, axis=1).max() <= R * (1 + 1e-9)
    assert rate_of_change(wf).max() <= A * (1 + 1e-6)
    assert rate_of_change(af).max() <= 2 * J * (1 + 1e-6)


def with_limits(**kw) -> PlatformConfig:
    c = CFG.model_copy(deep=True)
    for k, v in kw.items():
        section, name = k.split("__")
        setattr(c.drives if section == "drives" else c.cueing.follow, name, v)
    return c


@pytest.mark.parametrize("limits", [
    {}, {"follow__max_jerk_rad_s3": 1.0}, {"follow__max_jerk_rad_s3": 5.0},
    {"drives__max_sphere_jerk_rad_s3": 2.0}, {"follow__max_accel_rad_s2": 0.1},
    {"follow__track_wn_rad_s": 100.0, "follow__max_jerk_rad_s3": 5.0},
])
def test_at_the_envelopes_corners_the_follow_never_passes_its_cap_and_stops_with_the_vehicle(limits):
    """A low jerk limit (the follow's own, or the drives' halved) is braked in time, never
    overshot: a roll at 2.4 rad/s that stops within 10 ms is let go of within 1.5 s, 5 s at a
    jerk of 1 rad/s^3 (which is what such drives allow) or an acceleration of 0.1 rad/s^2
    (the follow lags far behind, then closes that angle first), never past R. (An earlier tracker
    passed R and the drives' 4 rad/s at a jerk of 1 and turned on for 24 s.)"""
    cfg = with_limits(**limits)
    rec = world_fixed_roll(2.4, seconds=12.0, ramp_s=0.01)
    stop = 4.0
    rec.w_B[rec.t >= stop] = 0.0
    rec.f_B[rec.t >= stop] = rec.f_B[np.flatnonzero(rec.t >= stop)[0]]
    om, wf, af, _, _, eng = run_ticks(rec, cfg)
    check_follow_limits(cfg, wf, af)
    R = design(cfg).prm[P_FOL_RATE]
    assert np.linalg.norm(om, axis=1).max() <= R + math.radians(2.0) + 0.05
    slow = design(cfg).prm[P_FOL_JERK_BRAKE] < 10.0 or design(cfg).prm[P_FOL_ACC] < 1.0
    let_go = int((stop + (5.0 if slow else 1.5)) / DT)
    assert np.linalg.norm(wf[let_go:], axis=1).max() < 0.01
    assert eng.clamp_count == 0


def test_a_sustained_roll_faster_than_the_sphere_may_turn_is_followed_at_the_limit():
    """4 rad/s at a world-fixed force: the follow runs at its cap (0.6 of the drives'
    4 rad/s), within its acceleration and jerk; once the onset has passed the commanded rate
    stays within that cap and the tilt law's 2 deg/s. (Each time the vehicle laps the
    cockpit, "down" comes round from behind and the follow's closing slows it for a moment:
    to 1.5 rad/s.)"""
    rec = world_fixed_roll(4.0)
    om, wf, af, _, _, eng = run_ticks(rec, CFG)
    check_follow_limits(CFG, wf, af)
    R = design(CFG).prm[P_FOL_RATE]
    n = np.linalg.norm(wf[3000:], axis=1)
    assert n.mean() > 0.9 * R and n.min() > 0.5 * R  # it does follow
    assert np.linalg.norm(om[3000:], axis=1).max() <= R + math.radians(2.0) + 1e-6
    assert rate_of_change(om[3000:]).max() <= design(CFG).prm[P_FOL_ACC] * 1.5
    assert eng.clamp_count == 0


def test_a_slow_ramp_through_the_cap_is_braked_onto_it():
    """A world-fixed roll whose rate climbs through R (2.4 rad/s) at 1 rad/s^2 and on to
    3 rad/s: the followed rate is brought onto its cap on the braking curve, not cut there
    (cut, its acceleration fell from 1 rad/s^2 to 0 in a tick: 1000 rad/s^3 against J)."""
    rec = world_fixed_roll(3.0, seconds=8.0, ramp_s=3.0)
    _, wf, af, _, _, _ = run_ticks(rec, CFG)
    check_follow_limits(CFG, wf, af)
    J = max(design(CFG).prm[P_FOL_JERK], design(CFG).prm[P_FOL_JERK_BRAKE])
    assert rate_of_change(af).max() <= J * (1 + 1e-6)


def test_a_retune_that_lowers_the_cap_mid_follow_brakes_the_rate_down():
    """At 2 rad/s of followed roll the drives' rate limit drops to 1 rad/s (the follow's cap
    to 0.6): the followed rate comes down at the braking acceleration, not in a tick."""
    rec = world_fixed_roll(2.0, seconds=8.0)
    low = with_limits(drives__max_sphere_rate_rad_s=1.0)
    _, wf, af, _, _, _ = run_ticks(rec, CFG, 5.0, lambda eng: eng.reconfigure(low))
    d = design(low)
    assert rate_of_change(wf).max() <= d.prm[P_FOL_ACC_BRAKE] * (1 + 1e-6)
    assert rate_of_change(af).max() <= 2 * d.prm[P_FOL_JERK_BRAKE] * (1 + 1e-6)
    assert abs(np.linalg.norm(wf[-1]) - d.prm[P_FOL_RATE]) < 1e-3


def test_at_a_control_rate_of_100_hz_the_tracker_settles_without_ringing():
    """The envelope allows a tracker of 100 rad/s at 100 Hz (wn dt = 1: its discrete loop
    would be unstable); the design holds wn dt to 0.25, and a sustained roll is followed at
    a steady rate."""
    c = with_limits(follow__track_wn_rad_s=100.0)
    c.rates.control_hz = 100.0
    rec = world_fixed_roll(1.5, seconds=10.0)
    eng = CueingEngine(c)
    wf, j = [], 0
    for k in range(1000):
        while j < len(rec) and rec.t[j] <= k * 0.01 + 1e-12:
            eng.push(rec.t[j], rec.f_B[j], rec.w_B[j], rec.q_NB[j])
            j += 1
        eng.tick(k * 0.01)
        wf.append(eng.st[S_FOL_WF:S_FOL_WF + 3].copy())
    w = np.linalg.norm(np.array(wf)[500:], axis=1)
    assert abs(w.mean() - 1.5) < 0.05 and w.std() < 1e-3, (w.mean(), w.std())


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0),
                          st.floats(-3 * G0, 3 * G0), st.floats(-3 * G0, 3 * G0), st.floats(-3 * G0, 3 * G0),
                          st.floats(0.05, 0.6)), min_size=2, max_size=8))
def test_on_random_input_the_follow_keeps_its_limits(segments):
    """Piecewise constant body rates (to 5 rad/s) and specific forces (to 3 g), held for
    random times: whatever the measure makes of them, the followed rate keeps its limits."""
    t, w, f, t0 = [], [], [], 0.0
    for *x, hold in segments:
        n = max(2, int(hold * 120))
        t.extend(t0 + np.arange(n) / 120.0)
        w.extend([x[0:3]] * n)
        f.extend([x[3:6]] * n)
        t0 += n / 120.0
    rec = VehicleRecording(np.array(t), np.array(f), np.array(w), np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)))
    _, wf, af, _, _, eng = run_ticks(rec, CFG)
    check_follow_limits(CFG, wf, af)
    assert eng.clamp_count == 0


# -- changes in the middle of a roll ------------------------------------------------------------


@pytest.mark.parametrize(("recording", "limits"), [
    ("negative_g", {}), ("sustained", {}), ("sustained", {"follow__max_accel_rad_s2": 1.0}),
    ("sustained", {"drives__max_sphere_jerk_rad_s3": 20.0}), ("sustained", {"follow__track_wn_rad_s": 2.0}),
])
def test_a_change_of_mode_mid_roll_waits_for_the_follow_to_close(recording, limits):
    """At the half roll's peak rate (2.1 rad/s, t = 3.5 s), or in a roll at 1.5 rad/s that
    goes on (where the follow would never close by itself), the mode changes to classical.
    It is taken once the follow has closed, and the commanded rate changes no faster than
    the same change makes it in the run without the follow (the step of any change of mode,
    ~70-90 rad/s^2 in one tick, which the drive side eases); taken at once, it stepped the
    rate by 2.4 rad/s in a tick. Low limits of the follow's own do not make it wait past
    its time: it closes at the drives' share."""
    cfg = with_limits(**limits)
    rec = maneuver("negative_g", duration_s=10.0) if recording == "negative_g" else world_fixed_roll(1.5, 10.0)

    def to_classical(cfg):
        c = cfg.model_copy(deep=True)
        c.cueing.mode = "classical"
        return lambda eng: eng.apply(CueingEngine.prepare(c))

    om, wf, _, _, mode, _ = run_ticks(rec, cfg, 3.5, to_classical(cfg))
    swap = int(np.flatnonzero(np.diff(mode))[0]) + 1
    assert 3.5 < swap * DT < 3.5 + follow_fade_s(design(cfg).prm)
    assert np.linalg.norm(wf[swap - 1]) < 1e-2
    ref_om = run_ticks(rec, without_follow(cfg), 3.5, to_classical(without_follow(cfg)))[0]
    ref = rate_of_change(ref_om[3400:]).max()
    assert rate_of_change(om[3400:]).max() <= max(ref, 6.0) * 1.05
    # closing: within a quarter of the follow's acceleration
    assert rate_of_change(wf[3500:swap]).max() <= 0.25 * design(cfg).prm[P_FOL_ACC_BRAKE] * (1 + 1e-6)

    at_once = engine_mod.CueingEngine._follow_let_go
    try:
        engine_mod.CueingEngine._follow_let_go = lambda self, p: True  # type: ignore[method-assign]
        om_now = run_ticks(rec, cfg, 3.5, to_classical(cfg), seconds=4.0)[0]
    finally:
        engine_mod.CueingEngine._follow_let_go = at_once  # type: ignore[method-assign]
    assert rate_of_change(om_now[3400:]).max() > 10 * max(ref, 6.0)


def test_a_retune_that_turns_the_follow_off_mid_roll_closes_it_within_its_limits():
    rec = maneuver("negative_g", duration_s=8.0)
    off = without_follow(CFG)
    om, wf, af, ks, _, _ = run_ticks(rec, CFG, 3.5, lambda eng: eng.reconfigure(off))
    check_follow_limits(CFG, wf, af)
    assert np.linalg.norm(wf[5000:], axis=1).max() < 1e-3 and ks[5000:].max() == 0.0
    assert rate_of_change(om[3400:]).max() <= 1.5 * design(CFG).prm[P_FOL_ACC]


def test_a_restart_mid_roll_goes_on_at_the_spheres_rate():
    """A stage restarted at the roll's peak picks the sphere up where it is (``preset``): the
    follow goes on from the sphere's own rate, no step (the first version of the follow
    stepped the rate at 1800 rad/s^2 here)."""
    rec = maneuver("negative_g", duration_s=8.0)

    def restart(eng):
        new = CueingEngine(CFG)
        new.preset(*eng.pose())
        return new

    om = run_ticks(rec, CFG, 3.5, restart)[0]
    base = run_ticks(rec, CFG, seconds=8.0)[0]
    assert rate_of_change(om[3400:]).max() <= 1.5 * design(CFG).prm[P_FOL_ACC]
    assert np.abs(om[3500:3600] - base[3500:3600]).max() < 0.05
    # with the follow off, a restart carries nothing into it (as before the follow existed)
    off = without_follow(CFG)

    def restart_off(eng):
        new = CueingEngine(off)
        new.preset(*eng.pose())
        return new

    _, wf, af, ks, _, _ = run_ticks(maneuver("aileron_roll", duration_s=8.0), off, 3.5, restart_off)
    assert not wf.any() and not af.any() and not ks.any()
