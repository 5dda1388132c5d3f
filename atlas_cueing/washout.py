"""Motion-cueing (washout) for a platform with unlimited rotation: one compiled tick.

Frames and conventions: ``atlas_cueing.frames`` (W and C are x forward, y right, z down;
quaternions scalar first; q_WC rotates cockpit vectors into W). Inputs per tick are the
vehicle's specific force f_B [m/s^2] and body rates w_B [rad/s] in body axes, and its
attitude q_NB (used by ``attitude`` mode only).

Modes (``cueing.mode``):

* ``classical``: Reid & Nahon small-angle washout, the hexapod baseline. Tilt from the
  low-passed specific force, theta = asin(k f_x / g), phi = -asin(k f_y / g), limited in
  angle and rate; body rates high-passed and integrated to angles (yaw washes out).
* ``unlimited`` (default): tilt coordination on SO(3). The cockpit turns so that "up" as
  seen in the cockpit, d_C = q_WC^* (-z_W), moves onto the low-passed specific force
  direction t_C at a rate min(k_c |angle|, tilt-rate limit), any attitude allowed,
  inverted included. The body rate is split into the part about d_C (yaw about the
  vertical: followed 1:1, it never tilts gravity) and the rest (high-passed: it tilts
  gravity). No Euler angles.
* ``attitude``: q_WC = q_NB, the sphere follows the vehicle 1:1.

In every mode the gantry takes the rest: a_W = K_t (q_WC f_B q_WC^* + g_W), the
acceleration that would make the cockpit's specific force equal the vehicle's, through a
3rd-order high-pass whose position, velocity and acceleration outputs feed the workspace
manager (``atlas_cueing.workspace``). Sphere rate Omega in W comes from the change of q_WC
over the tick, so integrating Omega reproduces the attitude exactly; wheel speeds are the
exact inverse kinematics omega = G Omega.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import threading
from dataclasses import dataclass

import numpy as np

from . import filters as flt
from .config import PlatformConfig
from .frames import G0, qexp, qlog, qmul, qnormalize, qrotate, qrotate_inv, rotation_between
from .jit import compiled, compiled_inline, flush
from .layout import Field, Layout
from .messages import COMMAND_ROW
from .workspace import limit_axis

MODES = {"classical": 0, "unlimited": 1, "attitude": 2, "mpc": 3}
CLASSICAL, UNLIMITED, ATTITUDE, MPC = 0, 1, 2, 3

# The layouts of the flat float64 vectors of the compiled tick, one table each
# (``atlas_cueing.layout``: offsets generated, overlap and contiguity checked at import).
# The constants are plain module-level ints: numba freezes them into the compiled tick.

#: Filter bank slots (each axis i = 0, 1, 2 at slot + i)
FILTERS = Layout("washout filters", [Field(k, 3) for k in ("pos", "vel", "acc", "tilt", "rate", "ang")])
F_POS, F_VEL, F_ACC, F_TILT, F_RATE, F_ANG = FILTERS.offsets("pos", "vel", "acc", "tilt", "rate", "ang")
N_FILTERS = FILTERS.size

#: Parameter vector
PARAMS = Layout("washout parameters", [
    Field("dt", unit="s"), Field("mode"), Field("tilt_gain"), Field("tilt_rate", unit="rad/s"),
    Field("tilt_k", unit="1/s"), Field("tilt_max", unit="rad"), Field("kp", unit="1/s^2"), Field("kv", unit="1/s"),
    Field("pos", 3, "m"), Field("vel", 3, "m/s"), Field("acc", 3, "m/s^2"), Field("jerk", 3, "m/s^3"),
    Field("tgain", 3), Field("rgain", 3),
    Field("comp_k", 3, doc="unlimited mode: c / K_t - 1 per axis, the tilt error's extra input gain"),
    Field("dc", N_FILTERS, doc="DC gain of each filter slot, for steady-state starts"),
    Field("oto_a", 4, doc="mpc mode: the otolith model at the control rate, x <- A x + B u (2 states)"),
    Field("oto_b", 2),
    Field("canal_a", 9, doc="mpc mode: the canal model (roll/pitch mean) at the control rate (3 states)"),
    Field("canal_b", 3),
    Field("fb_step", doc="mpc mode: the fallback blend's step per tick, dt / cueing.mpc.fallback_blend_s"),
    Field("gap_phi", 9, doc="mpc mode: the gap's decay over a tick, expm(A dt), A with three poles at "
                            "-1 / cueing.mpc.fallback_decay_s"),
    # the follow of rotations that turn the force with them (``_follow``, ``cueing.follow``)
    Field("fol_on", doc="1: the follow may open (cueing.follow.enabled)"),
    Field("fol_alpha", doc="the fast low-pass's step per tick, 1 - exp(-dt / follow.lp_s)"),
    Field("fol_m_alpha", doc="the coherence averages' step per tick, 1 - exp(-dt / follow.measure_s)"),
    Field("fol_k0", doc="coherence at which the follow begins to open"),
    Field("fol_eps2", unit="(rad/s)^2", doc="the measure's floor, squared"),
    Field("fol_kstep", doc="the gain's largest step per tick, dt / follow.open_s"),
    Field("fol_rate", unit="rad/s"), Field("fol_acc", unit="rad/s^2"), Field("fol_jerk", unit="rad/s^3"),
    Field("fol_acc_brake", unit="rad/s^2", doc="braking: the drives' share (fol_acc is at most this)"),
    Field("fol_jerk_brake", unit="rad/s^3", doc="braking: the drives' share (fol_jerk is at most this)"),
    Field("fol_wn", unit="rad/s"), Field("fol_cut", unit="rad"), Field("fol_close", unit="1/s"),
    Field("fol_lead", unit="s", doc="the fast low-pass's delay, by which its direction is carried ahead"),
])
P_DT, P_MODE, P_TILT_GAIN, P_TILT_RATE, P_TILT_K, P_TILT_MAX, P_KP, P_KV = PARAMS.offsets(
    "dt", "mode", "tilt_gain", "tilt_rate", "tilt_k", "tilt_max", "kp", "kv")
P_POS, P_VEL, P_ACC, P_JERK, P_TGAIN, P_RGAIN = PARAMS.offsets("pos", "vel", "acc", "jerk", "tgain", "rgain")
P_DC, P_COMP_K = PARAMS.offsets("dc", "comp_k")
P_OTO_A, P_OTO_B, P_CANAL_A, P_CANAL_B, P_FB_STEP = PARAMS.offsets("oto_a", "oto_b", "canal_a", "canal_b", "fb_step")
P_GAP_PHI = PARAMS.offsets("gap_phi")[0]
P_FOL_ON, P_FOL_ALPHA, P_FOL_M_ALPHA, P_FOL_K0, P_FOL_EPS2, P_FOL_KSTEP = PARAMS.offsets(
    "fol_on", "fol_alpha", "fol_m_alpha", "fol_k0", "fol_eps2", "fol_kstep")
P_FOL_RATE, P_FOL_ACC, P_FOL_JERK, P_FOL_WN, P_FOL_CUT, P_FOL_CLOSE, P_FOL_LEAD = PARAMS.offsets(
    "fol_rate", "fol_acc", "fol_jerk", "fol_wn", "fol_cut", "fol_close", "fol_lead")
P_FOL_ACC_BRAKE, P_FOL_JERK_BRAKE = PARAMS.offsets("fol_acc_brake", "fol_jerk_brake")
N_PARAMS = PARAMS.size

#: State vector; ``_initialise`` zeroes ``st[S_P:S_OM + 3]``, so p, v, a, om stay contiguous
STATE = Layout("washout state", [
    Field("q", 4), Field("p", 3, "m"), Field("v", 3, "m/s"), Field("a", 3, "m/s^2"), Field("om", 3, "rad/s"),
    Field("tilt", 2, "rad"), Field("init"), Field("clamps"),
    Field("psi0", unit="rad", doc="classical mode: the heading the yaw washout returns to (a preset's)"),
    Field("qoff", 4, doc="attitude mode: q_WC = qoff q_NB (identity, or a preset's offset)"),
    Field("fu", N_FILTERS, doc="the last input of each filter slot, for a live retune"),
    Field("blend", doc="progress s in [0, 1] of a live retune's blend (1: none running)"),
    Field("blend_step", doc="its step per tick, dt / cueing.retune_blend_s"),
    Field("mpc_p", 3, "m", doc="mpc mode: the plan's gantry position in W at this tick"),
    Field("mpc_v", 3, "m/s"), Field("mpc_a", 3, "m/s^2"),
    Field("mpc_om", 2, "rad/s", doc="the plan's tilt rates (x: about W's y, y: about -x of W)"),
    Field("mpc_k", doc="ticks since the plan in force began"),
    Field("mpc_fb", doc="fallback progress s in [0, 1] (0: the plan, 1: the unlimited filters)"),
    Field("mpc_fb_on", doc="1: falling back (or fallen back), 0: following the plan"),
    Field("mpc_gap", 9, doc="fallen back: the gap (p, v, a per axis) from the filters' desired motion to where "
                            "the plan left the gantry, closing smoothly"),
    Field("mpc_gap_set", doc="1 once the gap of this fallback is taken"),
    Field("oto", 6, doc="otolith model state of the specific-force error in W, 2 per axis"),
    Field("canal", 6, doc="canal model state of the plan's tilt rates, 3 per horizontal axis"),
    Field("fol_u", 3, "m/s^2", doc="follow: the fast low-pass of f_B (body axes)"),
    Field("fol_w", 3, "rad/s", doc="follow: the fast low-pass of w_B"),
    Field("fol_un", 3, doc="follow: the unit direction of fol_u at the last tick"),
    Field("fol_rho", 3, "rad/s", doc="follow: the rate at which that direction turns, low-passed like it"),
    Field("fol_m", 3, doc="follow: the averages <rho . w>, <rho . rho>, <w . w> [(rad/s)^2]"),
    Field("fol_k", doc="follow: the slewed gain in [0, 1]"),
    Field("fol_wf", 3, "rad/s", doc="follow: the followed rate (cockpit axes)"),
    Field("fol_af", 3, "rad/s^2", doc="follow: its rate of change"),
    Field("fol_tp", 3, "rad/s", doc="follow: the target of the last tick (its rate feeds forward)"),
    Field("fol_fade", doc="1: closing for a change of mode (no new opening)"),
    Field("fol_dn", doc="follow: ticks since the measure last ran"),
], contiguous={"motion": ("p", "v", "a", "om"), "plan": ("mpc_p", "mpc_v", "mpc_a", "mpc_om")})
S_Q, S_P, S_V, S_A, S_OM, S_TILT, S_INIT, S_CLAMPS = STATE.offsets(
    "q", "p", "v", "a", "om", "tilt", "init", "clamps")
S_FU, S_BLEND, S_BLEND_STEP = STATE.offsets("fu", "blend", "blend_step")
S_PSI0, S_QOFF = STATE.offsets("psi0", "qoff")
S_MPC_P, S_MPC_V, S_MPC_A, S_MPC_OM, S_MPC_K = STATE.offsets("mpc_p", "mpc_v", "mpc_a", "mpc_om", "mpc_k")
S_MPC_FB, S_MPC_FB_ON, S_OTO, S_CANAL = STATE.offsets("mpc_fb", "mpc_fb_on", "oto", "canal")
S_MPC_GAP, S_MPC_GAP_SET = STATE.offsets("mpc_gap", "mpc_gap_set")
S_FOL_U, S_FOL_W, S_FOL_UN, S_FOL_M, S_FOL_K = STATE.offsets("fol_u", "fol_w", "fol_un", "fol_m", "fol_k")
S_FOL_RHO, S_FOL_DN = STATE.offsets("fol_rho", "fol_dn")
S_FOL_WF, S_FOL_AF, S_FOL_TP, S_FOL_FADE = STATE.offsets("fol_wf", "fol_af", "fol_tp", "fol_fade")
INIT_FRESH, INIT_RUNNING, INIT_PRESET = 0.0, 1.0, 2.0
N_STATE = STATE.size

#: The plan the mpc mode follows (``atlas_cueing.mpc``): per step, the gantry's jerk per
#: axis of W [m/s^3] and the tilt accelerations [rad/s^2], each held for ``step_ticks``.
PLAN_MAX_STEPS = 60
PLAN_INPUTS = 5  # j_x, j_y, j_z, alpha_x, alpha_y
PLAN = Layout("mpc plan", [Field("steps"), Field("step_ticks"), Field("u", PLAN_INPUTS * PLAN_MAX_STEPS)])
L_STEPS, L_STEP_TICKS, L_U = PLAN.offsets("steps", "step_ticks", "u")
N_PLAN = PLAN.size

#: Command row: p(3) v(3) a(3) q_WC(4) Omega(3) Omega_dot(3) wheels(n), the motion command's table
C_P, C_V, C_A, C_Q, C_OM, C_OMD, C_WHEELS = COMMAND_ROW.offsets("p", "v", "a", "q_WC", "Omega", "Omega_dot", "wheels")
COMMAND_FIELDS = tuple(COMMAND_ROW.columns())


@dataclass(frozen=True)
class WashoutDesign:
    """The discrete filters and parameters of one config, ready for the compiled tick."""

    dt: float
    filters: dict[str, flt.DiscreteFilter]
    fb: np.ndarray  # (N_FILTERS, MAX_ORDER + 1)
    fa: np.ndarray
    prm: np.ndarray  # (N_PARAMS,)


#: The last designs, by what they depend on: validating a change (the api, each stage),
#: preparing it and a rollback to a recent config design the same filters again; a c2d of
#: the 24 filters costs 0.1-0.4 s here.
_DESIGNS: collections.OrderedDict[str, WashoutDesign] = collections.OrderedDict()
_DESIGNS_MAX = 16
_DESIGNS_LOCK = threading.Lock()


def design(cfg: PlatformConfig) -> WashoutDesign:
    """Design and discretise every washout filter of ``cfg`` at the control rate (a copy of
    a recent design of the same ``cueing``, ``gantry`` and control rate when there is one)."""
    key = json.dumps([cfg.cueing.model_dump(mode="json"), cfg.gantry.model_dump(mode="json"),
                      cfg.perception.model_dump(mode="json"), cfg.rates.control_hz,
                      # what the follow takes of the drives (``FOLLOW_DRIVE_SHARE``)
                      [cfg.drives.max_sphere_rate_rad_s, cfg.drives.max_sphere_accel_rad_s2,
                       cfg.drives.max_sphere_jerk_rad_s3]],
                     sort_keys=True)
    with _DESIGNS_LOCK:
        d = _DESIGNS.get(key)
        if d is not None:
            _DESIGNS.move_to_end(key)
    if d is None:
        d = _design(cfg)  # outside the lock: a design on the retune worker never blocks another
        with _DESIGNS_LOCK:
            _DESIGNS[key] = d
            while len(_DESIGNS) > _DESIGNS_MAX:
                _DESIGNS.popitem(last=False)
    return WashoutDesign(dt=d.dt, filters={k: dataclasses.replace(f, b=f.b.copy(), a=f.a.copy())
                                           for k, f in d.filters.items()},
                         fb=d.fb.copy(), fa=d.fa.copy(), prm=d.prm.copy())


def vestibular_models(cfg: PlatformConfig) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray],
                                                    tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Continuous (A, B, C) of the otolith (2 states) and of the canal for the horizontal
    axes (3 states; its long time constant the mean of roll's and pitch's) of
    ``cfg.perception``: what the mpc mode predicts the pilot perceives."""
    o, c = cfg.perception.otolith, cfg.perception.canal
    oto = flt.state_space(flt.otolith(o.K, o.tL_s, o.tS_s, o.tA_s))
    can = flt.state_space(flt.canal(0.5 * (c.tL_s[0] + c.tL_s[1]), c.tS_s, c.tA_s))
    return oto, can


def _design(cfg: PlatformConfig) -> WashoutDesign:
    c = cfg.cueing
    dt = 1.0 / cfg.rates.control_hz
    m = c.discretisation
    tr, ti, ro = c.translational, c.tilt, c.rotational
    fs: dict[str, flt.DiscreteFilter] = {}
    slots: list[tuple[int, flt.DiscreteFilter]] = []
    # Each slot is gain x filter (the channel gains sit in the numerators), so that a change
    # of gain is a change of design like any other, blended in by a live retune.
    gains = np.ones(N_FILTERS)
    for i, ax in enumerate("xyz"):
        hp = flt.highpass3(tr.hp_wn_rad_s[i], tr.hp_zeta[i], tr.hp_break_rad_s[i])
        wn = tr.hp_wn_rad_s[i]
        for slot, name, k in ((F_ACC, "acc", 0), (F_VEL, "vel", 1), (F_POS, "pos", 2)):
            f = flt.discretise(flt.integrate(hp, k), dt, m, wn)
            fs[f"translational_{name}_{ax}"] = f
            slots.append((slot + i, f))
            gains[slot + i] = tr.gain[i]
        f = flt.discretise(flt.lowpass2(ti.lp_wn_rad_s, ti.lp_zeta), dt, m, ti.lp_wn_rad_s)
        fs[f"tilt_lp_{ax}"] = f
        slots.append((F_TILT + i, f))
    for i, ax in enumerate(("roll", "pitch", "yaw")):
        wn = ro.hp_wn_rad_s[i]
        hp = flt.highpass2(wn, ro.hp_zeta[i])
        f = flt.discretise(hp, dt, m, wn)
        fs[f"rotational_rate_{ax}"] = f
        slots.append((F_RATE + i, f))
        f = flt.discretise(flt.integrate(hp, 1), dt, m, wn)
        fs[f"rotational_angle_{ax}"] = f
        slots.append((F_ANG + i, f))
        gains[F_RATE + i] = gains[F_ANG + i] = ro.gain[i]
    fb = np.zeros((N_FILTERS, flt.MAX_ORDER + 1))
    fa = np.zeros((N_FILTERS, flt.MAX_ORDER + 1))
    dc = np.zeros(N_FILTERS)
    for slot, f in slots:
        fb[slot], fa[slot] = f.padded()
        fb[slot] *= gains[slot]
        dc[slot] = f.dc_gain * gains[slot]

    lim = cfg.gantry.limits
    wn_t = cfg.gantry.track_wn_rad_s
    prm = np.zeros(N_PARAMS)
    prm[P_DT] = dt
    prm[P_MODE] = MODES[c.mode]
    prm[P_TILT_GAIN] = ti.gain
    prm[P_TILT_RATE] = math.radians(ti.rate_limit_deg_s)
    prm[P_TILT_K] = ti.convergence_1_s
    prm[P_TILT_MAX] = math.radians(ti.classical_max_deg)
    prm[P_KP] = wn_t**2
    prm[P_KV] = 2.0 * wn_t
    prm[P_POS:P_POS + 3] = lim.position_m
    prm[P_VEL:P_VEL + 3] = lim.velocity_m_s
    prm[P_ACC:P_ACC + 3] = lim.acceleration_m_s2
    prm[P_JERK:P_JERK + 3] = lim.jerk_m_s3
    prm[P_TGAIN:P_TGAIN + 3] = tr.gain
    prm[P_RGAIN:P_RGAIN + 3] = ro.gain
    prm[P_DC:P_DC + N_FILTERS] = dc
    # The translational filters carry the gain K_t in their numerators; the tilt error enters
    # their input scaled by c / K_t - 1 so that it leaves them with the gain c (see
    # ``_translational_input``). A zero channel gain cannot carry it.
    for i in range(3):
        k_t = tr.gain[i]
        prm[P_COMP_K + i] = ti.compensation_gain / k_t - 1.0 if abs(k_t) > 1e-6 else 0.0
    # mpc mode: the vestibular models of the error the planner starts from, at the tick
    (Ao, Bo, _), (Ac, Bc, _) = vestibular_models(cfg)
    Aod, Bod = flt.zoh(Ao, Bo, dt)
    Acd, Bcd = flt.zoh(Ac, Bc, dt)
    prm[P_OTO_A:P_OTO_A + 4], prm[P_OTO_B:P_OTO_B + 2] = Aod.ravel(), Bod
    prm[P_CANAL_A:P_CANAL_A + 9], prm[P_CANAL_B:P_CANAL_B + 3] = Acd.ravel(), Bcd
    prm[P_FB_STEP] = dt / c.mpc.fallback_blend_s
    # the fallback's gap g closes as g''' + 3 w g'' + 3 w^2 g' + w^3 g = 0 (continuous in p, v, a)
    wg = 1.0 / c.mpc.fallback_decay_s
    Ag = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-wg ** 3, -3 * wg ** 2, -3 * wg]])
    prm[P_GAP_PHI:P_GAP_PHI + 9] = flt.zoh(Ag, np.zeros(3), dt)[0].ravel()
    # the follow: its limits inside the drives' (the rest of the command keeps its headroom)
    fo, dr = c.follow, cfg.drives
    prm[P_FOL_ON] = 1.0 if fo.enabled else 0.0
    prm[P_FOL_ALPHA] = -math.expm1(-dt / fo.lp_s)
    prm[P_FOL_M_ALPHA] = -math.expm1(-dt / fo.measure_s)
    prm[P_FOL_K0] = fo.coherence
    prm[P_FOL_EPS2] = fo.floor_rad_s ** 2
    prm[P_FOL_KSTEP] = dt / fo.open_s
    prm[P_FOL_RATE] = min(fo.max_rate_rad_s, FOLLOW_DRIVE_SHARE[0] * dr.max_sphere_rate_rad_s)
    # braking at the drives' share, whatever the follow's own (lower) limits
    prm[P_FOL_ACC_BRAKE] = FOLLOW_DRIVE_SHARE[1] * dr.max_sphere_accel_rad_s2
    prm[P_FOL_JERK_BRAKE] = FOLLOW_DRIVE_SHARE[2] * dr.max_sphere_jerk_rad_s3
    prm[P_FOL_ACC] = min(fo.max_accel_rad_s2, prm[P_FOL_ACC_BRAKE])
    prm[P_FOL_JERK] = min(fo.max_jerk_rad_s3, prm[P_FOL_JERK_BRAKE])
    # the tracker's discrete loop rings from wn dt = 0.5 and is unstable from 0.83: kept at a
    # quarter (at 1 kHz 250 rad/s, above the envelope's 100; at 100 Hz 25 rad/s)
    prm[P_FOL_WN] = min(fo.track_wn_rad_s, TRACK_WN_DT_MAX / dt)
    prm[P_FOL_CUT] = math.radians(fo.cut_deg)
    prm[P_FOL_CLOSE] = fo.close_1_s
    prm[P_FOL_LEAD] = fo.lp_s
    return WashoutDesign(dt=dt, filters=fs, fb=fb, fa=fa, prm=prm)


#: The largest share of the drives' sphere rate, acceleration and jerk the follow takes.
FOLLOW_DRIVE_SHARE = (0.6, 0.5, 0.5)
#: The largest wn dt of the follow's tracker.
TRACK_WN_DT_MAX = 0.25
#: The follow closes the angle from "up" to the force fully below CLOSE_FULL, not at all
#: beyond CLOSE_NONE [rad].
CLOSE_FULL, CLOSE_NONE = math.radians(45.0), math.radians(90.0)
#: The share of the follow's acceleration limit it closes at before a change of mode.
FADE_ACCEL_SHARE = 0.25
#: The follow opens not at all below FORCE_NONE g of specific force, fully from FORCE_FULL g.
FORCE_NONE, FORCE_FULL = 0.3, 0.6
#: Closed and at rest, the follow's measure runs every this many ticks.
MEASURE_EVERY = 4.0
#: Below these the follow counts as closed (a change of mode waits for it) [rad/s, rad/s^2].
FOLLOW_CLOSED_RATE, FOLLOW_CLOSED_ACCEL = 1e-3, 1e-2


def follow_fade_s(prm: np.ndarray) -> float:
    """The longest the follow takes to close for a change of mode [s]: from its cap at a
    quarter of the braking acceleration, after the jerk's ramps, the gain's slew and the
    tracker's linear tail, with half a second to spare."""
    a, j = FADE_ACCEL_SHARE * prm[P_FOL_ACC_BRAKE], prm[P_FOL_JERK_BRAKE]
    # the last term: the tracker's linear tail, e = (e0 + b t) exp(-wn t), to FOLLOW_CLOSED_RATE
    return float(prm[P_FOL_RATE] / a + 2.0 * a / j + prm[P_DT] / prm[P_FOL_KSTEP] + 0.5 + 12.0 / prm[P_FOL_WN])


def follow_closed(st: np.ndarray) -> bool:
    """The follow gives nothing (its rate and acceleration below ``FOLLOW_CLOSED_*``)."""
    return bool(np.linalg.norm(st[S_FOL_WF:S_FOL_WF + 3]) < FOLLOW_CLOSED_RATE
                and np.linalg.norm(st[S_FOL_AF:S_FOL_AF + 3]) < FOLLOW_CLOSED_ACCEL)

UP_C = (0.0, 0.0, -1.0)  # "up" in a level cockpit (z down)
ROLL_AXIS = (1.0, 0.0, 0.0)  # the cockpit rolls over when the demand is exactly inverted


@compiled
def _tilt_target(f0: float, f1: float, f2: float, k: float) -> tuple[float, float, float]:
    """Unit direction the cockpit's "up" should take: the low-passed specific force,
    blended towards level (-z_C) by 1 - k. In free fall (|f| ~ 0) there is no demand."""
    n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    if n < 1e-6:
        return UP_C
    t0, t1, t2 = k * f0 / n, k * f1 / n, k * f2 / n - (1.0 - k)
    tn = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if tn < 1e-9:
        return UP_C
    return (t0 / tn, t1 / tn, t2 / tn)


@compiled
def _translational_input(q, f, tgt, k0: float, k1: float, k2: float) -> tuple[float, float, float]:
    """Input of the translational channel in W (before the filters' gain K_t) [m/s^2].

    The gantry acceleration that makes the cockpit's specific force equal the vehicle's is
        a_W = R_WC f_B + g_W = R_WC (f_B - G0 t_C) + e_W,   e_W = G0 R_WC t_C + g_W,
    where t_C is the unit direction of the sustained specific force onto which the tilt
    coordination carries "up", and e_W = G0 R_WC (t_C - d_C) the gravity that the cockpit's
    attitude tilts into it away from that target (the rotational channel's onsets, the
    tilt's own lag). The filters scale their input by K_t; e_W enters scaled by
    k = c / K_t - 1 as well, so it leaves them with the compensation gain c:
        K_t HP[a_W + (c / K_t - 1) e_W] = HP[K_t (a_W - e_W) + c e_W].
    """
    fW = qrotate(q, f)
    u0, u1, u2 = fW[0], fW[1], fW[2] + G0
    if k0 != 0.0 or k1 != 0.0 or k2 != 0.0:
        tW = qrotate(q, tgt)
        u0 += k0 * G0 * tW[0]
        u1 += k1 * G0 * tW[1]
        u2 += k2 * G0 * (tW[2] + 1.0)
    return u0, u1, u2


@compiled
def _q_from_euler(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """q = qz(psi) qy(theta) qx(phi), aerospace Z-Y-X (classical mode's small angles)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@compiled
def _classical_tilt_target(fl: float, k: float, max_rad: float) -> float:
    """Small-angle tilt [rad] whose gravity component gives k * fl: asin(k fl / g), limited."""
    lim = math.sin(max_rad)
    return math.asin(min(max(k * fl / G0, -lim), lim))


@compiled
def _norm3(x0: float, x1: float, x2: float) -> float:
    return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


@compiled
def _follow_start(f, w, d, om0: float, om1: float, om2: float, st: np.ndarray, prm: np.ndarray) -> None:
    """The follow at a (re)start, on the input (f_B, w_B) with the cockpit's "up" d and the
    sphere's rate om (cockpit axes) [rad/s]: the fast low-passes on the input, the averages
    empty, the followed rate the sphere's own about the cockpit's horizontal axes (within
    the follow's limit), and the gain that makes the target that rate's share of the
    vehicle's. So a restart or a change of mode mid-roll goes on at the rate the sphere
    had, and the measure decides from there (a fresh start: om = 0, nothing followed)."""
    for i in range(3):
        st[S_FOL_U + i] = f[i]
        st[S_FOL_W + i] = w[i]
        st[S_FOL_M + i] = 0.0
        st[S_FOL_AF + i] = 0.0
        st[S_FOL_RHO + i] = 0.0
    n = _norm3(f[0], f[1], f[2])
    for i in range(3):
        st[S_FOL_UN + i] = f[i] / n if n > 1e-3 else d[i]
    od = om0 * d[0] + om1 * d[1] + om2 * d[2]
    wf0, wf1, wf2 = om0 - od * d[0], om1 - od * d[1], om2 - od * d[2]
    wfn = _norm3(wf0, wf1, wf2)
    if wfn > prm[P_FOL_RATE]:
        k = prm[P_FOL_RATE] / wfn
        wf0, wf1, wf2, wfn = k * wf0, k * wf1, k * wf2, prm[P_FOL_RATE]
    st[S_FOL_WF], st[S_FOL_WF + 1], st[S_FOL_WF + 2] = wf0, wf1, wf2
    st[S_FOL_TP], st[S_FOL_TP + 1], st[S_FOL_TP + 2] = wf0, wf1, wf2
    st[S_FOL_K] = 0.0
    st[S_FOL_FADE] = 0.0
    st[S_FOL_DN] = 0.0
    # The sphere's rate is taken as a follow in progress (the gain and the averages as if
    # it had been explained for a while) only where the cockpit's "up" is on the force, as a
    # follow keeps it; elsewhere (another mode's onset mid-roll) it winds down from there.
    wd = w[0] * d[0] + w[1] * d[1] + w[2] * d[2]
    wp0, wp1, wp2 = w[0] - wd * d[0], w[1] - wd * d[1], w[2] - wd * d[2]
    wpn = _norm3(wp0, wp1, wp2)
    un = (st[S_FOL_UN], st[S_FOL_UN + 1], st[S_FOL_UN + 2])
    gap = math.acos(min(max(d[0] * un[0] + d[1] * un[1] + d[2] * un[2], -1.0), 1.0))
    if prm[P_FOL_ON] < 0.5:  # off: nothing is carried into it (a restart as without the follow)
        st[S_FOL_WF] = st[S_FOL_WF + 1] = st[S_FOL_WF + 2] = 0.0
        st[S_FOL_TP] = st[S_FOL_TP + 1] = st[S_FOL_TP + 2] = 0.0
    elif wpn > 1e-6 and wfn > 1e-6 and gap < CLOSE_FULL:
        st[S_FOL_K] = min(wfn / wpn, 1.0)
        st[S_FOL_M] = wf0 * wp0 + wf1 * wp1 + wf2 * wp2
        st[S_FOL_M + 1] = wfn * wfn
        st[S_FOL_M + 2] = wpn * wpn
        st[S_FOL_RHO], st[S_FOL_RHO + 1], st[S_FOL_RHO + 2] = wf0, wf1, wf2


@compiled
def _at_rest(st: np.ndarray) -> bool:
    """The followed rate, its rate of change and the last target all exactly 0."""
    for i in range(3):
        if st[S_FOL_WF + i] != 0.0 or st[S_FOL_AF + i] != 0.0 or st[S_FOL_TP + i] != 0.0:
            return False
    return True


@compiled_inline
def _track(t0: float, t1: float, t2: float, st: np.ndarray, prm: np.ndarray, dt: float) -> None:
    """The followed rate w_f one tick on towards the target w* = t [rad/s], never past R.

    Its rate of change a_f = w_f' moves towards
        a_d = v + e_hat min(wn |e| / 2, sqrt(J |e|), A),   e = w* - w_f,  v = w*' (fed forward)
    at 2 wn (a_d - a_f), within J: linear and critically damped at wn near the target, and
    beyond that on the braking curve of half the jerk (a_f^2 / J <= |e|: what a_f needs to
    come back to zero at J / 2 is within the error), so that a low jerk limit is braked in
    time instead of overshot. The cap R is a target as well: outward, a_d is held to the
    braking curve to it, and |w_f| <= R outright (or no more than it was, after a retune
    lowered R: then it is braked down, not cut). |a_f| <= A. Braking (a_f against w_f) may
    use the drives' share (A_b, J_b) even where A and J are set lower: a vehicle that stops
    is not followed on for seconds. Closing for a change of mode: at a quarter of A_b, so
    that the onset high-pass, fed what the follow gives up, passes little of it. (A ramp
    of the target that stops is passed by about a_f^2 / (2 J): the feedforward is not held
    to the braking curve; the cap is.)"""
    fade = st[S_FOL_FADE] > 0.5
    R, A, J = prm[P_FOL_RATE], prm[P_FOL_ACC], prm[P_FOL_JERK]
    a_was = _norm3(st[S_FOL_AF], st[S_FOL_AF + 1], st[S_FOL_AF + 2])
    Ab, Jb = prm[P_FOL_ACC_BRAKE], prm[P_FOL_JERK_BRAKE]
    w0, w1, w2 = st[S_FOL_WF], st[S_FOL_WF + 1], st[S_FOL_WF + 2]
    f0, f1, f2 = st[S_FOL_AF], st[S_FOL_AF + 1], st[S_FOL_AF + 2]
    braking = f0 * w0 + f1 * w1 + f2 * w2 < 0.0
    if fade:
        A, J = FADE_ACCEL_SHARE * Ab, Jb
    elif braking:  # the own limits are at most these
        A, J = Ab, Jb
    # a lower limit than the last tick's (braking ended, a retune) is reached at the jerk
    # J_b, not in one tick
    A = max(A, a_was - Jb * dt)
    v0, v1, v2 = (t0 - st[S_FOL_TP]) / dt, (t1 - st[S_FOL_TP + 1]) / dt, (t2 - st[S_FOL_TP + 2]) / dt
    st[S_FOL_TP], st[S_FOL_TP + 1], st[S_FOL_TP + 2] = flush(t0), flush(t1), flush(t2)
    e0, e1, e2 = t0 - w0, t1 - w1, t2 - w2
    en = _norm3(e0, e1, e2)
    m = min(0.5 * prm[P_FOL_WN] * en, math.sqrt(J * en), A)
    k = m / en if en > 1e-12 else 0.0
    d0, d1, d2 = v0 + k * e0, v1 + k * e1, v2 + k * e2
    dn = _norm3(d0, d1, d2)
    if dn > A:
        c = A / dn
        d0, d1, d2 = c * d0, c * d1, c * d2
    # the cap is a target too: outward, no more than the braking curve to it allows (so
    # that the outright cap below only ever takes off rounding)
    wm = _norm3(w0, w1, w2)
    cap = max(R, wm)  # above R after a retune lowered it: braked, not cut
    if wm > 1e-12:
        room = cap - wm
        out = (d0 * w0 + d1 * w1 + d2 * w2) / wm
        allow = min(0.5 * prm[P_FOL_WN] * room, math.sqrt(J * room))
        if out > allow:
            c = (out - allow) / wm
            d0, d1, d2 = d0 - c * w0, d1 - c * w1, d2 - c * w2
    kj = 2.0 * prm[P_FOL_WN]
    j0, j1, j2 = kj * (d0 - f0), kj * (d1 - f1), kj * (d2 - f2)
    jn = _norm3(j0, j1, j2)
    if jn > J:
        c = J / jn
        j0, j1, j2 = c * j0, c * j1, c * j2
    f0, f1, f2 = f0 + j0 * dt, f1 + j1 * dt, f2 + j2 * dt
    fn = _norm3(f0, f1, f2)
    if fn > A:
        c = A / fn
        f0, f1, f2 = c * f0, c * f1, c * f2
    w0, w1, w2 = w0 + f0 * dt, w1 + f1 * dt, w2 + f2 * dt
    wn_ = _norm3(w0, w1, w2)
    if wn_ > cap:  # outright: at the cap, nothing outward is kept either
        R = cap
        c = R / wn_
        w0, w1, w2 = c * w0, c * w1, c * w2
        out = (f0 * w0 + f1 * w1 + f2 * w2) / (R * R)
        if out > 0.0:
            f0, f1, f2 = f0 - out * w0, f1 - out * w1, f2 - out * w2
    st[S_FOL_WF], st[S_FOL_WF + 1], st[S_FOL_WF + 2] = flush(w0), flush(w1), flush(w2)
    st[S_FOL_AF], st[S_FOL_AF + 1], st[S_FOL_AF + 2] = flush(f0), flush(f1), flush(f2)


@compiled_inline
def _follow(f, w, d, st: np.ndarray, prm: np.ndarray, dt: float) -> tuple[float, float, float, float]:
    """The follow of rotations that turn the specific force with them, one tick: the
    followed rate w_f (cockpit axes, perpendicular to "up" d) [rad/s] and the gain k_s.

    A vehicle whose force is fixed in the world sees its direction u = f_B / |f_B| turn in
    body axes as u' = -w x u; a cockpit turning at rho keeps its "up" on u when
    u' = -rho x u. So where rho (measured from the fast low-passed u) equals the vehicle's
    rate about the horizontal axes w_perp, the sphere can turn with the vehicle at its rate
    and give both the rotation and "down" 1:1. Where the force turns with the body (a
    coordinated roll, a loop, an aileron roll at 1 g), rho ~ 0 and nothing is followed.

        coherence  c = 2 <rho . w_perp> / (<rho^2> + <w_perp^2> + floor^2)   (<= 1; 1 only for rho = w_perp)
        target     k_t = clip((c - c0) / (1 - c0), 0, 1),   k_s slewed to it at 1 / open_s
        followed   w* = k_s (w_perp - k_close g), less what would carry d further than cut
                   from u, |w*| <= R  (w_perp the vehicle's, on time; g the rotation from d to
                   u carried ahead by the low-pass's delay; the closing fades out from 45 to 90 deg)
        tracked    within |w_f| <= R, |w_f'| <= A, |w_f''| <= J, w*' fed forward (``_track``)

    The averages are taken before the ratio (the nonlinearity), of the fast low-passed w and
    u, so a ratio of noise does not ratchet; the measure is symmetric, so neither a force
    turning without rotation nor a rotation without the force's turn opens it."""
    a = prm[P_FOL_ALPHA]
    for i in range(3):
        st[S_FOL_U + i] = flush(st[S_FOL_U + i] + a * (f[i] - st[S_FOL_U + i]))
        st[S_FOL_W + i] = flush(st[S_FOL_W + i] + a * (w[i] - st[S_FOL_W + i]))
    # Closed and at rest, the measure runs every MEASURE_EVERY ticks (its averages span half
    # a second, its input is low-passed over 50 ms): the rest of the time the tick costs
    # six products. Open, it runs every tick.
    st[S_FOL_DN] += 1.0
    ks = st[S_FOL_K]
    if ks == 0.0 and st[S_FOL_DN] < MEASURE_EVERY and _at_rest(st):
        return 0.0, 0.0, 0.0, 0.0
    dn = st[S_FOL_DN]
    st[S_FOL_DN] = 0.0
    an = a if dn == 1.0 else 1.0 - (1.0 - a) ** dn
    u0, u1, u2 = st[S_FOL_U], st[S_FOL_U + 1], st[S_FOL_U + 2]
    n = _norm3(u0, u1, u2)
    p = (st[S_FOL_UN], st[S_FOL_UN + 1], st[S_FOL_UN + 2])
    r0 = r1 = r2 = 0.0
    un = p
    if n > 1e-3:  # in free fall the force has no direction: nothing turns
        un = (u0 / n, u1 / n, u2 / n)
        # un = p - dt rho x p over the tick, so rho = -(p x un) / dt (sin of an angle of at
        # most rate dt ~ 0.03 rad: within 2e-4 of it; a direction that flips through a
        # zero force gives no rate, not pi / dt)
        T = dn * dt
        r0 = -(p[1] * un[2] - p[2] * un[1]) / T
        r1 = -(p[2] * un[0] - p[0] * un[2]) / T
        r2 = -(p[0] * un[1] - p[1] * un[0]) / T
    st[S_FOL_UN], st[S_FOL_UN + 1], st[S_FOL_UN + 2] = un[0], un[1], un[2]
    # (decaying states are flushed out of the subnormal range: ``jit.flush``)
    st[S_FOL_RHO] = flush(st[S_FOL_RHO] + an * (r0 - st[S_FOL_RHO]))
    st[S_FOL_RHO + 1] = flush(st[S_FOL_RHO + 1] + an * (r1 - st[S_FOL_RHO + 1]))
    st[S_FOL_RHO + 2] = flush(st[S_FOL_RHO + 2] + an * (r2 - st[S_FOL_RHO + 2]))
    # both about the cockpit's horizontal axes (about d: yaw, followed 1:1 anyway)
    wl0, wl1, wl2 = st[S_FOL_W], st[S_FOL_W + 1], st[S_FOL_W + 2]
    wld = wl0 * d[0] + wl1 * d[1] + wl2 * d[2]
    wl0, wl1, wl2 = wl0 - wld * d[0], wl1 - wld * d[1], wl2 - wld * d[2]
    rd = r0 * d[0] + r1 * d[1] + r2 * d[2]
    q0, q1, q2 = r0 - rd * d[0], r1 - rd * d[1], r2 - rd * d[2]
    ma = prm[P_FOL_M_ALPHA]
    if dn != 1.0:
        ma = 1.0 - (1.0 - ma) ** dn
    st[S_FOL_M] = flush(st[S_FOL_M] + ma * (q0 * wl0 + q1 * wl1 + q2 * wl2 - st[S_FOL_M]))
    st[S_FOL_M + 1] = flush(st[S_FOL_M + 1] + ma * (q0 * q0 + q1 * q1 + q2 * q2 - st[S_FOL_M + 1]))
    st[S_FOL_M + 2] = flush(st[S_FOL_M + 2] + ma * (wl0 * wl0 + wl1 * wl1 + wl2 * wl2 - st[S_FOL_M + 2]))
    coh = 2.0 * st[S_FOL_M] / (st[S_FOL_M + 1] + st[S_FOL_M + 2] + prm[P_FOL_EPS2])
    k0 = prm[P_FOL_K0]
    kt = min(max((coh - k0) / (1.0 - k0), 0.0), 1.0)
    # with little force there is little "down" to keep: the vehicle's pilot is nearly
    # weightless, and following would swing the cockpit's 1 g round them (none below
    # FORCE_NONE g, all of it from FORCE_FULL g)
    sf = min(max((n / G0 - FORCE_NONE) / (FORCE_FULL - FORCE_NONE), 0.0), 1.0)
    kt *= sf * sf * (3.0 - 2.0 * sf)
    if prm[P_FOL_ON] < 0.5 or st[S_FOL_FADE] > 0.5:
        kt = 0.0
    step = prm[P_FOL_KSTEP] * dn
    ks += min(max(kt - ks, -step), step)
    st[S_FOL_K] = ks
    if ks == 0.0 and _at_rest(st):  # closed and at rest: the target is 0 and stays so
        return 0.0, 0.0, 0.0, 0.0
    # the target: k_s times the vehicle's rate about the horizontal axes, at most R
    wd = w[0] * d[0] + w[1] * d[1] + w[2] * d[2]
    t0, t1, t2 = ks * (w[0] - wd * d[0]), ks * (w[1] - wd * d[1]), ks * (w[2] - wd * d[2])
    # u carried ahead by the low-pass's delay, u_a = u - lead (rho x u) (rho low-passed like
    # u), and the rotation g from d to it: a rate w widens that angle where w . g > 0
    # (d' = -w x d). The follow
    # closes it (-k_s k_close g: the angle an onset lost before the follow opened), and
    # takes nothing that would widen it past the cut.
    L = prm[P_FOL_LEAD]
    h0, h1, h2 = st[S_FOL_RHO], st[S_FOL_RHO + 1], st[S_FOL_RHO + 2]
    a0 = un[0] - L * (h1 * un[2] - h2 * un[1])
    a1 = un[1] - L * (h2 * un[0] - h0 * un[2])
    a2 = un[2] - L * (h0 * un[1] - h1 * un[0])
    an = _norm3(a0, a1, a2)
    if an > 1e-9:
        g = rotation_between(d, (a0 / an, a1 / an, a2 / an), ROLL_AXIS)
        gang = _norm3(g[0], g[1], g[2])
        # it closes what an onset lost (up to CLOSE_FULL), and fades out to CLOSE_NONE: it
        # does not chase "down" round when the vehicle turns faster than the follow may
        # (the gap then grows on, and its direction flips at pi)
        sc = min(max((CLOSE_NONE - gang) / (CLOSE_NONE - CLOSE_FULL), 0.0), 1.0)
        kc = ks * prm[P_FOL_CLOSE] * sc * sc * (3.0 - 2.0 * sc)
        t0, t1, t2 = t0 - kc * g[0], t1 - kc * g[1], t2 - kc * g[2]
        # the cut, ramped in from half of it to all of it: the angle changes at (w - rho) . g
        # / |g| (u itself moves as u' = -rho x u), so what is cut is the part of the target
        # that would widen it, less what the force's own turn takes back (rho low-passed
        # like u): a vehicle that laps a follow at its cap does not stop it. The cut only
        # takes away: it never turns the cockpit after the force.
        half = 0.5 * prm[P_FOL_CUT]
        if gang > half:
            s = min((gang - half) / half, 1.0)
            s = s * s * (3.0 - 2.0 * s)
            back = (h0 * g[0] + h1 * g[1] + h2 * g[2]) / gang
            c = (t0 * g[0] + t1 * g[1] + t2 * g[2]) / gang - max(back, 0.0)
            if c > 0.0:
                t0, t1, t2 = t0 - s * c * g[0] / gang, t1 - s * c * g[1] / gang, t2 - s * c * g[2] / gang
    tn = _norm3(t0, t1, t2)
    if tn > prm[P_FOL_RATE]:
        k = prm[P_FOL_RATE] / tn
        t0, t1, t2 = k * t0, k * t1, k * t2
    # the followed rate tracks the target within its rate, acceleration and jerk
    _track(t0, t1, t2, st, prm, dt)
    # what is used: its part about the horizontal axes of this tick's d
    w0, w1, w2 = st[S_FOL_WF], st[S_FOL_WF + 1], st[S_FOL_WF + 2]
    fd = w0 * d[0] + w1 * d[1] + w2 * d[2]
    return w0 - fd * d[0], w1 - fd * d[1], w2 - fd * d[2], ks


@compiled
def _step(fb: np.ndarray, fa: np.ndarray, fz: np.ndarray, st: np.ndarray, wb: float, i: int, x: float) -> float:
    """Filter slot i steps on input x (kept in st for a retune).

    During the blend of a live retune (``wb`` > 0, the old design's weight), row
    i + N_FILTERS of the bank still runs the design in force before it, on the same input,
    and the output moves from that design's to the new one's along a smoothstep in the
    blend's progress s (continuous, with a continuous slope):
        y = y_new + wb (y_old - y_new),  wb = 1 - s^2 (3 - 2 s).
    """
    st[S_FU + i] = x
    y = flt.tdf2_step(fb, fa, fz, i, x)
    if wb > 0.0:
        y = y + wb * (flt.tdf2_step(fb, fa, fz, i + N_FILTERS, x) - y)
    return y


@compiled
def _steady(fb: np.ndarray, fa: np.ndarray, fz: np.ndarray, prm: np.ndarray, i: int, x: float) -> None:
    flt.tdf2_steady(fb, fa, fz, i, x, prm[P_DC + i] * x)


@compiled
def _compensation(prm: np.ndarray, ks: float) -> tuple[float, float, float]:
    """The tilt error's extra input gains (c' / K_t - 1) with c' = (1 - k_s) c + k_s K_t:
    while the follow gives the force's turn (k_s), the tilt law's target t_C lags the force
    by its low-pass and the follow keeps "up" on the force itself, so there is no tilt error
    to treat apart: the channel takes a_W = R_WC f_B + g_W at its own gain K_t."""
    g = 1.0 - ks
    return g * prm[P_COMP_K], g * prm[P_COMP_K + 1], g * prm[P_COMP_K + 2]


@compiled
def _steady_translational(f, q, st: np.ndarray, fb: np.ndarray, fa: np.ndarray, fz: np.ndarray,
                          prm: np.ndarray, mode: int) -> None:
    """The translational filters in steady state on their input at attitude q."""
    if mode == UNLIMITED or mode == MPC:
        tgt = _tilt_target(f[0], f[1], f[2], prm[P_TILT_GAIN])
        k0, k1, k2 = _compensation(prm, st[S_FOL_K])
        uW = _translational_input(q, f, tgt, k0, k1, k2)
    else:
        uW = _translational_input(q, f, UP_C, 0.0, 0.0, 0.0)
    for i in range(3):
        for slot in (F_POS, F_VEL, F_ACC):
            _steady(fb, fa, fz, prm, slot + i, uW[i])


@compiled
def _start_plan(st: np.ndarray) -> None:
    """mpc mode at a (re)start: fallen back fully, so that the filters run from the gantry's
    state and the first plan takes over from there; the vestibular models at rest."""
    for i in range(3):
        st[S_MPC_P + i], st[S_MPC_V + i], st[S_MPC_A + i] = st[S_P + i], st[S_V + i], st[S_A + i]
    st[S_MPC_OM] = st[S_MPC_OM + 1] = 0.0
    st[S_MPC_K] = 0.0
    st[S_MPC_FB] = st[S_MPC_FB_ON] = 1.0
    st[S_MPC_GAP_SET] = 0.0  # the filters' start and the gantry's state: the gap closes from there
    st[S_OTO:S_OTO + 6] = 0.0
    st[S_CANAL:S_CANAL + 6] = 0.0


@compiled
def _initialise(f, w, qv, st: np.ndarray, fb: np.ndarray, fa: np.ndarray, fz: np.ndarray,
                prm: np.ndarray) -> None:
    """Start in steady state on the first input: no start-up transient, gantry at home.

    With a preset pose (``S_INIT == INIT_PRESET``, see :func:`preset_pose`) the cockpit
    attitude, gantry state and sphere rate are kept: a restarted stage picks the platform
    up where it is, and the washout brings it on from there.
    """
    mode = int(prm[P_MODE])
    preset = st[S_INIT] == INIT_PRESET
    for i in range(3):
        _steady(fb, fa, fz, prm, F_TILT + i, f[i])
    if preset:
        q = (st[S_Q], st[S_Q + 1], st[S_Q + 2], st[S_Q + 3])
        d = qrotate_inv(q, UP_C)
        follows = mode == UNLIMITED or mode == MPC
        # the follow goes on at the sphere's rate (in the modes that have it), the onset
        # high-pass steady on the rest
        om = qrotate_inv(q, (st[S_OM], st[S_OM + 1], st[S_OM + 2])) if follows else (0.0, 0.0, 0.0)
        _follow_start(f, w, d, om[0], om[1], om[2], st, prm)
        if follows:
            wd = w[0] * d[0] + w[1] * d[1] + w[2] * d[2]
            for i in range(3):
                _steady(fb, fa, fz, prm, F_RATE + i, w[i] - wd * d[i] - st[S_FOL_WF + i])
        elif mode == CLASSICAL:
            # roll and pitch carried by the tilt state, the heading by a constant offset the
            # yaw washout returns to (shifting the angle filter's state instead to output the
            # heading would ring for seconds at hundreds of times the signal: see ``retune``)
            st[S_TILT] = math.atan2(2 * (q[0] * q[1] + q[2] * q[3]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))
            st[S_TILT + 1] = math.asin(min(max(2 * (q[0] * q[2] - q[3] * q[1]), -1.0), 1.0))
            st[S_PSI0] = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
            for i in range(3):
                _steady(fb, fa, fz, prm, F_ANG + i, w[i])
        else:
            # attitude: follow the vehicle's attitude changes 1:1 from where the cockpit is,
            # q_WC = qoff q_NB with qoff = q_WC q_NB^* now
            qo = qnormalize(qmul(q, (qv[0], -qv[1], -qv[2], -qv[3])))
            for i in range(4):
                st[S_QOFF + i] = qo[i]
        _steady_translational(f, q, st, fb, fa, fz, prm, mode)
        _start_plan(st)
        st[S_INIT] = INIT_RUNNING
        st[S_BLEND] = 1.0
        return
    st[S_PSI0] = 0.0
    st[S_QOFF], st[S_QOFF + 1], st[S_QOFF + 2], st[S_QOFF + 3] = 1.0, 0.0, 0.0, 0.0
    if mode == UNLIMITED or mode == MPC:
        # The cockpit starts already tilted onto the sustained specific force.
        tgt = _tilt_target(f[0], f[1], f[2], prm[P_TILT_GAIN])
        r = rotation_between(UP_C, tgt, ROLL_AXIS)
        q = qexp((-r[0], -r[1], -r[2]))
        d = qrotate_inv(q, UP_C)
        wd = w[0] * d[0] + w[1] * d[1] + w[2] * d[2]
        for i in range(3):
            wp = w[i] - wd * d[i]
            _steady(fb, fa, fz, prm, F_RATE + i, wp)
    elif mode == CLASSICAL:
        st[S_TILT] = -_classical_tilt_target(f[1], prm[P_TILT_GAIN], prm[P_TILT_MAX])
        st[S_TILT + 1] = _classical_tilt_target(f[0], prm[P_TILT_GAIN], prm[P_TILT_MAX])
        for i in range(3):
            _steady(fb, fa, fz, prm, F_ANG + i, w[i])
        q = _q_from_euler(st[S_TILT], st[S_TILT + 1], 0.0)
    else:
        q = (qv[0], qv[1], qv[2], qv[3])
    _follow_start(f, w, qrotate_inv(q, UP_C), 0.0, 0.0, 0.0, st, prm)  # nothing followed yet
    for i in range(4):
        st[S_Q + i] = q[i]
    _steady_translational(f, q, st, fb, fa, fz, prm, mode)
    st[S_P:S_OM + 3] = 0.0
    _start_plan(st)
    st[S_INIT] = INIT_RUNNING
    st[S_BLEND] = 1.0


def retune(fb: np.ndarray, fa: np.ndarray, fz: np.ndarray, new: WashoutDesign, st: np.ndarray,
           blend_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The filter bank (2 N_FILTERS rows: the new design, then the one in force) for a live
    retune to ``new``, and the blend started in ``st``.

    A slot whose design did not change keeps its state exactly (a retune to the same
    config changes nothing, bit for bit). A changed slot starts in its steady state for
    its last input; its old design keeps running beside it, and the output blends from
    the old design's to the new one's over ``blend_s`` [s] (see ``_step``), so nothing
    steps and nothing carries state across designs that would not fit it. (Shifting a
    new filter's state so its next output matches the old one's, as a bumpless transfer
    of one sample, is ill-conditioned at 1 kHz: the internal states of a high-pass near
    z = 1 differ by the output over (1 - pole) ~ 1 / (wn dt), and the filter then rings
    for seconds with hundreds of times the signal.)

    Call only when no blend runs (``st[S_BLEND] >= 1``); the engine queues a retune that
    arrives during one.
    """
    n = N_FILTERS
    nb, na, nz = np.vstack([new.fb, fb[:n]]), np.vstack([new.fa, fa[:n]]), np.zeros_like(fz)
    changed = False
    for i in range(n):
        nz[n + i] = fz[i]
        if np.array_equal(new.fb[i], fb[i]) and np.array_equal(new.fa[i], fa[i]):
            nz[i] = fz[i]
        else:
            x = float(st[S_FU + i])
            flt.tdf2_steady(nb, na, nz, i, x, new.prm[P_DC + i] * x)
            changed = True
    if changed:
        st[S_BLEND] = 0.0
        st[S_BLEND_STEP] = new.dt / blend_s
    return nb, na, nz


def preset_pose(st: np.ndarray, q_WC, p, v, a, Omega) -> None:
    """Start the next tick from this platform state instead of home (a restart)."""
    st[S_Q:S_Q + 4] = np.asarray(q_WC, dtype=float) / np.linalg.norm(q_WC)
    st[S_P:S_P + 3] = p
    st[S_V:S_V + 3] = v
    st[S_A:S_A + 3] = a
    st[S_OM:S_OM + 3] = Omega
    st[S_INIT] = INIT_PRESET


@compiled
def _plan_step(st: np.ndarray, pl: np.ndarray) -> int:
    """The step of the plan in force at this tick (``steps``: beyond its end)."""
    n, T = int(pl[L_STEPS]), int(pl[L_STEP_TICKS])
    if T <= 0:
        return n
    return min(int(st[S_MPC_K]) // T, n)


@compiled
def _follow_plan(st: np.ndarray, pl: np.ndarray, prm: np.ndarray, ps: int, i: int, p_f: float, v_f: float,
                 a_f: float, dt: float) -> tuple[float, float, float]:
    """mpc mode, gantry axis i: the desired (p, v, a) of this tick.

    Following a plan: its state, which then moves on one tick at the step's jerk j, exactly
    for a jerk held over the tick:
        p += v dt + a dt^2/2 + j dt^3/6,  v += a dt + j dt^2/2,  a += j dt.
    Fallen back: the unlimited filters' (p_f, v_f, a_f) plus the gap g from them to where
    the plan left the gantry, taken at the first tick of the fallback and closing smoothly
    (``gap_phi``): nothing steps, and the gantry is not hurried across to the filters'
    position (a blend of the two positions over half a second pushed heave to 1.5 m/s^2).
    The plan's state follows, so that the next plan takes over from there."""
    if st[S_MPC_FB_ON] > 0.5:
        g = S_MPC_GAP + 3 * i
        if st[S_MPC_GAP_SET] < 0.5:
            st[g], st[g + 1], st[g + 2] = st[S_MPC_P + i] - p_f, st[S_MPC_V + i] - v_f, st[S_MPC_A + i] - a_f
        g0, g1, g2 = st[g], st[g + 1], st[g + 2]
        p, v, a = p_f + g0, v_f + g1, a_f + g2
        st[S_MPC_P + i], st[S_MPC_V + i], st[S_MPC_A + i] = p, v, a
        for r in range(3):
            st[g + r] = prm[P_GAP_PHI + 3 * r] * g0 + prm[P_GAP_PHI + 3 * r + 1] * g1 + prm[P_GAP_PHI + 3 * r + 2] * g2
        return p, v, a
    p, v, a = st[S_MPC_P + i], st[S_MPC_V + i], st[S_MPC_A + i]
    j = pl[L_U + PLAN_INPUTS * ps + i] if ps < int(pl[L_STEPS]) else 0.0
    st[S_MPC_P + i] = p + v * dt + 0.5 * a * dt * dt + j * dt * dt * dt / 6.0
    st[S_MPC_V + i] = v + a * dt + 0.5 * j * dt * dt
    st[S_MPC_A + i] = a + j * dt
    return p, v, a


@compiled
def _mpc_end_of_tick(st: np.ndarray, pl: np.ndarray, prm: np.ndarray, ps: int, q, f,
                     out: np.ndarray, dap0: float, dap1: float, dt: float) -> None:
    """mpc mode, after the tick: the plan's tilt rates move on at the step's tilt
    accelerations, the fallback's blend moves on, and the vestibular models run on what
    this tick commanded (the state the next plan starts from):
        otolith per axis of W on e_W = (a_W - g_W) - R_WC f_B (the cockpit's specific force
        minus the vehicle's, in W);  canal per horizontal axis on the tilt rates applied."""
    if st[S_MPC_FB_ON] < 0.5:  # following: the tilt rates move on (fallen back: held, then blended)
        if ps < int(pl[L_STEPS]):
            st[S_MPC_OM] += pl[L_U + PLAN_INPUTS * ps + 3] * dt
            st[S_MPC_OM + 1] += pl[L_U + PLAN_INPUTS * ps + 4] * dt
        st[S_MPC_K] += 1.0
    if st[S_MPC_FB_ON] > 0.5 and st[S_MPC_FB] < 1.0:
        st[S_MPC_FB] = min(1.0, st[S_MPC_FB] + prm[P_FB_STEP])
    fW = qrotate(q, f)
    for i in range(3):
        e = out[C_A + i] - (G0 if i == 2 else 0.0) - fW[i]
        x0, x1 = st[S_OTO + 2 * i], st[S_OTO + 2 * i + 1]
        st[S_OTO + 2 * i] = prm[P_OTO_A] * x0 + prm[P_OTO_A + 1] * x1 + prm[P_OTO_B] * e
        st[S_OTO + 2 * i + 1] = prm[P_OTO_A + 2] * x0 + prm[P_OTO_A + 3] * x1 + prm[P_OTO_B + 1] * e
    for i in range(2):
        u = dap0 if i == 0 else dap1
        b = S_CANAL + 3 * i
        x0, x1, x2 = st[b], st[b + 1], st[b + 2]
        for r in range(3):
            st[b + r] = (prm[P_CANAL_A + 3 * r] * x0 + prm[P_CANAL_A + 3 * r + 1] * x1
                         + prm[P_CANAL_A + 3 * r + 2] * x2 + prm[P_CANAL_B + r] * u)


@compiled
def washout_tick(f, w, qv, st: np.ndarray, fb: np.ndarray, fa: np.ndarray, fz: np.ndarray,
                 prm: np.ndarray, G: np.ndarray, pl: np.ndarray, out: np.ndarray) -> None:
    """One control tick: vehicle (f_B, w_B, q_NB) -> motion command row ``out`` (19 + n).

    State ``st`` and filter states ``fz`` are updated in place; ``pl``: the plan the mpc
    mode follows (``PLAN``; unused by the other modes).
    """
    if st[S_INIT] != INIT_RUNNING:
        _initialise(f, w, qv, st, fb, fa, fz, prm)
    dt = prm[P_DT]
    mode = int(prm[P_MODE])
    q = (st[S_Q], st[S_Q + 1], st[S_Q + 2], st[S_Q + 3])
    tgt = UP_C
    sb = st[S_BLEND]
    wb = 1.0 - sb * sb * (3.0 - 2.0 * sb) if sb < 1.0 else 0.0  # the old design's weight

    fl0 = _step(fb, fa, fz, st, wb, F_TILT, f[0])
    fl1 = _step(fb, fa, fz, st, wb, F_TILT + 1, f[1])
    fl2 = _step(fb, fa, fz, st, wb, F_TILT + 2, f[2])

    fbw = 0.0  # mpc mode: the fallback's weight (0: the plan, 1: the unlimited filters)
    full_fb = False
    if mode == MPC:
        fs = st[S_MPC_FB]
        fbw = fs * fs * (3.0 - 2.0 * fs)
        full_fb = fs >= 1.0
    dap0 = dap1 = 0.0  # mpc mode: the tilt rates applied, in the plan's coordinates
    if mode == UNLIMITED or mode == MPC:
        # "up" as seen in the cockpit, and where the sustained specific force wants it
        d = qrotate_inv(q, UP_C)
        tgt = _tilt_target(fl0, fl1, fl2, prm[P_TILT_GAIN])
        # A cockpit turning at w_c sees a W-fixed vector move as d' = -w_c x d, so carrying d
        # onto tgt about n = (d x tgt)/|d x tgt| needs w_tilt = -rate n, rate <= tilt limit.
        rv = rotation_between(d, tgt, ROLL_AXIS)
        ang = math.sqrt(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2)
        rate = min(prm[P_TILT_K] * ang, prm[P_TILT_RATE])
        k_tilt = rate / ang if ang > 1e-12 else 0.0
        wt0, wt1, wt2 = -k_tilt * rv[0], -k_tilt * rv[1], -k_tilt * rv[2]
        # the follow of a rotation that turns the force with it (``_follow``)
        wf0, wf1, wf2, ks = _follow(f, w, d, st, prm, dt)
        if mode == MPC:
            # the plan's tilt: omega_W = (-om_y, om_x, 0) (see ``atlas_cueing.mpc``), blended
            # into the filters' tilt law by the fallback's weight
            ft = qrotate(q, (wt0, wt1, wt2))
            if full_fb:  # the plan takes over from here when the next one comes (the rate
                # applied: the tilt law's, resting while the follow gives the force's turn)
                st[S_MPC_OM], st[S_MPC_OM + 1] = (1.0 - ks) * ft[1], -(1.0 - ks) * ft[0]
            tp = qrotate_inv(q, (-st[S_MPC_OM + 1], st[S_MPC_OM], 0.0))
            wt0, wt1, wt2 = tp[0] + fbw * (wt0 - tp[0]), tp[1] + fbw * (wt1 - tp[1]), tp[2] + fbw * (wt2 - tp[2])
        # while the follow keeps "up" on the force, the tilt law (whose target lags it) rests
        wt0, wt1, wt2 = (1.0 - ks) * wt0, (1.0 - ks) * wt1, (1.0 - ks) * wt2
        if mode == MPC:
            at = qrotate(q, (wt0, wt1, wt2))
            dap0, dap1 = at[1], -at[0]
        # w_B = (w_B . d) d  [about the vertical: followed]  +  w_perp  [tilting: the part the
        # force's turn explains followed (w_f), the rest high-passed]
        wd = w[0] * d[0] + w[1] * d[1] + w[2] * d[2]
        wc0 = wd * d[0] + wt0 + wf0 + _step(fb, fa, fz, st, wb, F_RATE, w[0] - wd * d[0] - wf0)
        wc1 = wd * d[1] + wt1 + wf1 + _step(fb, fa, fz, st, wb, F_RATE + 1, w[1] - wd * d[1] - wf1)
        wc2 = wd * d[2] + wt2 + wf2 + _step(fb, fa, fz, st, wb, F_RATE + 2, w[2] - wd * d[2] - wf2)
        # q_WC <- q_WC exp(w_c dt): body-frame rotation over the tick
        q_new = qnormalize(qmul(q, qexp((wc0 * dt, wc1 * dt, wc2 * dt))))
    elif mode == CLASSICAL:
        th_t = _classical_tilt_target(fl0, prm[P_TILT_GAIN], prm[P_TILT_MAX])
        ph_t = -_classical_tilt_target(fl1, prm[P_TILT_GAIN], prm[P_TILT_MAX])
        step = prm[P_TILT_RATE] * dt
        st[S_TILT] += min(max(ph_t - st[S_TILT], -step), step)
        st[S_TILT + 1] += min(max(th_t - st[S_TILT + 1], -step), step)
        a0 = _step(fb, fa, fz, st, wb, F_ANG, w[0])
        a1 = _step(fb, fa, fz, st, wb, F_ANG + 1, w[1])
        a2 = _step(fb, fa, fz, st, wb, F_ANG + 2, w[2])
        q_new = _q_from_euler(st[S_TILT] + a0, st[S_TILT + 1] + a1, a2 + st[S_PSI0])
    else:
        q_new = qnormalize(qmul((st[S_QOFF], st[S_QOFF + 1], st[S_QOFF + 2], st[S_QOFF + 3]),
                                (qv[0], qv[1], qv[2], qv[3])))

    # Omega in W from the change of attitude over the tick: q_new q^* = exp(Omega dt)
    Om = qlog(qmul(q_new, (q[0], -q[1], -q[2], -q[3])))
    for i in range(3):
        Om_i = Om[i] / dt
        out[C_OMD + i] = (Om_i - st[S_OM + i]) / dt
        out[C_OM + i] = Om_i
        st[S_OM + i] = Om_i
    for i in range(4):
        st[S_Q + i] = q_new[i]
        out[C_Q + i] = q_new[i]

    # Translational channel: K_t high-pass (q_WC f_B q_WC^* + g_W), the tilt error at gain
    # c in the unlimited (and mpc) mode (``_translational_input``) -> workspace
    if mode == UNLIMITED or mode == MPC:
        c0, c1, c2 = _compensation(prm, st[S_FOL_K])
        uW = _translational_input(q_new, f, tgt, c0, c1, c2)
    else:
        uW = _translational_input(q_new, f, UP_C, 0.0, 0.0, 0.0)
    ps = _plan_step(st, pl) if mode == MPC else 0
    for i in range(3):
        u = uW[i]
        p_d = _step(fb, fa, fz, st, wb, F_POS + i, u)
        v_d = _step(fb, fa, fz, st, wb, F_VEL + i, u)
        a_d = _step(fb, fa, fz, st, wb, F_ACC + i, u)
        if mode == MPC:
            p_d, v_d, a_d = _follow_plan(st, pl, prm, ps, i, p_d, v_d, a_d, dt)
        p, v, a, clamped = limit_axis(
            st[S_P + i], st[S_V + i], st[S_A + i], p_d, v_d, a_d,
            prm[P_POS + i], prm[P_VEL + i], prm[P_ACC + i], prm[P_JERK + i],
            prm[P_KP], prm[P_KV], dt,
        )
        st[S_P + i], st[S_V + i], st[S_A + i] = p, v, a
        st[S_CLAMPS] += clamped
        out[C_P + i], out[C_V + i], out[C_A + i] = p, v, a
    if mode == MPC:
        if st[S_MPC_FB_ON] > 0.5:
            st[S_MPC_GAP_SET] = 1.0
        _mpc_end_of_tick(st, pl, prm, ps, q_new, f, out, dap0, dap1, dt)

    if st[S_BLEND] < 1.0:
        st[S_BLEND] = min(1.0, st[S_BLEND] + st[S_BLEND_STEP])

    # Exact inverse kinematics: omega_k = G_k . Omega
    for k in range(G.shape[0]):
        out[C_WHEELS + k] = G[k, 0] * out[C_OM] + G[k, 1] * out[C_OM + 1] + G[k, 2] * out[C_OM + 2]
