"""Cueing fidelity of the default mode, judged against hand derivations.

The cockpit's specific force is computed here from the command row with scipy's Rotation
(f_C = R_CW (a_W - g_W)), and the perceived signal with scipy.signal's continuous-time
simulation of the otolith model K (tA s + 1) / ((tL s + 1)(tS s + 1)) (Telban & Cardullo
parameters, docs/cueing.md): neither is the project's code path.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

from atlas_cueing.config import default_config
from atlas_cueing.engine import VehicleRecording, replay
from atlas_cueing.frames import G0
from atlas_cueing.maneuvers import maneuver
from atlas_cueing.perception import false_cue_mask, false_cue_time
from atlas_cueing.washout import C_A, C_OM, C_Q

DT = 1e-3


def cockpit_force(out: np.ndarray) -> np.ndarray:
    """f_C = R_CW (a_W - g_W), g_W = [0, 0, +G0] (W: z down)."""
    q = out[:, 1 + C_Q:1 + C_Q + 4]
    R_WC = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
    return R_WC.inv().apply(out[:, 1 + C_A:1 + C_A + 3] - [0.0, 0.0, G0])


def cockpit_rate(out: np.ndarray) -> np.ndarray:
    q = out[:, 1 + C_Q:1 + C_Q + 4]
    R_WC = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
    return R_WC.inv().apply(out[:, 1 + C_OM:1 + C_OM + 3])


def otolith_lsim(f: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Perceived specific force on one axis, from rest at f[0] (steady state)."""
    o = default_config().perception.otolith
    sys = signal.lti([o.K * o.tA_s, o.K], np.polymul([o.tL_s, 1.0], [o.tS_s, 1.0]))
    ss = signal.StateSpace(sys)
    x0 = np.linalg.solve(-ss.A, ss.B[:, 0] * f[0])  # steady state on the first sample
    _, y, _ = signal.lsim(ss, f, t - t[0], X0=x0)
    return y


def canal_lsim(w: np.ndarray, t: np.ndarray, axis: int) -> np.ndarray:
    """Perceived angular velocity on one axis from rest: the canal model
    (1/tS) s^2 / ((s + 1/tA)(s + 1/tL)(s + 1/tS))."""
    c = default_config().perception.canal
    den = np.polymul(np.polymul([1.0, 1.0 / c.tA_s], [1.0, 1.0 / c.tL_s[axis]]), [1.0, 1.0 / c.tS_s])
    _, y, _ = signal.lsim(signal.lti([1.0 / c.tS_s, 0.0, 0.0], den), w, t - t[0])
    return y


def roll_step(p_deg_s: float, t_on: float = 1.0, t_len: float = 1.0, total: float = 20.0) -> VehicleRecording:
    """Roll rate p for t_len seconds (20 ms cosine ramps), at 1 g along body z throughout
    (an aileron roll's start): the vehicle's pilot feels no lateral force."""
    t = np.arange(0.0, total, 1.0 / 120.0)
    ramp = lambda x: 0.5 - 0.5 * np.cos(math.pi * np.clip(x, 0, 1))  # noqa: E731
    p = math.radians(p_deg_s) * (ramp((t - t_on) / 0.02) - ramp((t - t_on - t_len) / 0.02))
    w = np.column_stack([p, np.zeros_like(t), np.zeros_like(t)])
    f = np.tile([0.0, 0.0, -G0], (len(t), 1))
    return VehicleRecording(t=t, f_B=f, w_B=w, q_NB=np.tile([1.0, 0, 0, 0], (len(t), 1)))


def test_false_cue_definition_counts_wrong_sign_and_spurious_cues():
    veh = np.array([0.0, 0.0, 1.0, 1.0, -1.0, 0.05])
    cock = np.array([0.0, 0.5, 1.0, -0.5, -0.2, 0.05])
    # sample 1: cockpit above, vehicle not; 3: opposite signs, both above; 4: a weaker
    # cue of the right sign is not false; 5: both below threshold
    assert false_cue_mask(veh, cock, 0.1).tolist() == [False, True, False, True, False, False]
    assert false_cue_time(veh, cock, 0.1, 0.5) == 1.0


def test_roll_onset_in_a_coordinated_turn_gives_no_lateral_cue_above_threshold():
    """A coordinated turn: tan(phi) = V psi_dot / g puts the specific force on body z, so the
    vehicle's pilot feels no lateral force (checked on the manoeuvre itself). The cockpit's
    roll onset tilts gravity into it; the gantry cancels what is left above threshold."""
    cfg = default_config()
    rec = maneuver("coordinated_turn", duration_s=20.0)
    assert np.abs(rec.f_B[:, 1]).max() < 1e-9
    out = replay(cfg, rec)
    f_hat_y = otolith_lsim(cockpit_force(out)[:, 1], out[:, 0])
    assert np.abs(f_hat_y).max() < cfg.perception.otolith.threshold_m_s2


def test_roll_onset_is_given_at_the_vehicle_rate_and_returned_below_the_canal_threshold():
    """A 1 s roll at 10 deg/s: the cockpit starts rolling at the vehicle's rate, the pilot
    perceives the onset (the canal model's output above threshold, the same sign), and the
    return that brings the cockpit level again is never felt (below threshold)."""
    cfg = default_config()
    p = 10.0  # deg/s for 1 s, from t = 1 s
    out = replay(cfg, roll_step(p))
    t = out[:, 0]
    w_x = np.degrees(cockpit_rate(out)[:, 0])
    # the onset: at the end of the 20 ms ramp the cockpit rolls at the vehicle's rate
    # (the rotational high-pass passes a step 1:1 at its first instant)
    assert w_x[(t > 1.0) & (t < 1.06)].max() > 0.8 * p
    w_hat = np.degrees(canal_lsim(np.radians(w_x), t, 0))
    th = cfg.perception.canal.threshold_deg_s
    assert w_hat[(t > 1.0) & (t < 2.0)].max() > th  # the onset reads
    # once the vehicle has stopped rolling, nothing the cockpit does is felt as a roll
    assert np.abs(w_hat[t > 2.2]).max() < th
    # and it is a return: the cockpit ends level (within 0.5 deg)
    q = out[-1, 1 + C_Q:1 + C_Q + 4]
    assert math.degrees(2 * math.acos(min(1.0, abs(q[0])))) < 0.5


def test_a_sustained_surge_still_gives_the_tilt_cue_within_one_degree():
    """0.3 g forward, level: the vehicle's specific force points atan(0.3) = 16.70 deg from
    the vertical; once the tilt has settled the cockpit's points the same way."""
    out = replay(default_config(), maneuver("surge_step", duration_s=25.0))
    k = (out[:, 0] > 16.0) & (out[:, 0] < 22.0)
    f_c = cockpit_force(out)[k]
    f_v = np.array([0.3 * G0, 0.0, -G0])
    ang = np.degrees(np.arccos(f_c @ f_v / (np.linalg.norm(f_c, axis=1) * np.linalg.norm(f_v))))
    assert ang.max() < 1.0
