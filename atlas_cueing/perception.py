"""What the pilot perceives, in the vehicle and in the cockpit, and how close they are.

Vestibular models (parameters in ``perception:`` of the config; the defaults and where they
come from: ``docs/cueing.md``, "Judging the cue"):

* semicircular canals, per axis: w_hat/w = (1/tS) s^2 / ((s + 1/tA)(s + 1/tL)(s + 1/tS)),
  tL = 6.1 / 5.3 / 10.2 s (roll / pitch / yaw), tS = 0.1 s, tA = 30 s;
* otoliths, per axis: f_hat/f = K (tA s + 1) / ((tL s + 1)(tS s + 1)), K = 0.4,
  tL = 5.33 s, tS = 0.66 s, tA = 13.2 s.

In the cockpit (pilot at the sphere centre) the specific force is f_C = R_CW (a_W - g_W)
and the angular velocity w_C = R_CW Omega, from the motion command.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import filters as flt
from .config import PerceptionConfig, PlatformConfig
from .engine import VehicleRecording
from .frames import G_W, rotation_matrix
from .washout import C_A, C_OM, C_P, C_Q, C_V

AXES = ("x", "y", "z")
ROT_AXES = ("roll", "pitch", "yaw")


@dataclass(frozen=True)
class Signals:
    """Time series on the command grid: specific force [m/s^2] and angular velocity
    [rad/s], in the pilot's axes (body for the vehicle, cockpit for the platform)."""

    t: np.ndarray
    f: np.ndarray
    w: np.ndarray


def vehicle_signals(rec: VehicleRecording, t: np.ndarray) -> Signals:
    """The vehicle's f_B and w_B, linearly interpolated onto times t."""
    f = np.column_stack([np.interp(t, rec.t, rec.f_B[:, i]) for i in range(3)])
    w = np.column_stack([np.interp(t, rec.t, rec.w_B[:, i]) for i in range(3)])
    return Signals(t=t, f=f, w=w)


def cockpit_signals(out: np.ndarray) -> Signals:
    """f_C = R_CW (a_W - g_W) and w_C = R_CW Omega from engine output rows (t first)."""
    R_WC = rotation_matrix(out[:, 1 + C_Q:1 + C_Q + 4])
    a_W = out[:, 1 + C_A:1 + C_A + 3]
    Om = out[:, 1 + C_OM:1 + C_OM + 3]
    f = np.einsum("kji,kj->ki", R_WC, a_W - G_W)
    w = np.einsum("kji,kj->ki", R_WC, Om)
    return Signals(t=out[:, 0], f=f, w=w)


@functools.lru_cache(maxsize=64)
def _otolith(K: float, tL: float, tS: float, tA: float, dt: float) -> flt.DiscreteFilter:
    return flt.discretise(flt.otolith(K, tL, tS, tA), dt, "tustin", None)


@functools.lru_cache(maxsize=64)
def _canal(tL: float, tS: float, tA: float, dt: float) -> flt.DiscreteFilter:
    return flt.discretise(flt.canal(tL, tS, tA), dt, "tustin", None)


def perceived(sig: Signals, cfg: PerceptionConfig, dt: float) -> Signals:
    """Run the otolith and canal models over a whole signal (scipy lfilter), starting in
    steady state on the first sample."""
    oto = cfg.otolith
    f_hat = np.empty_like(sig.f)
    w_hat = np.empty_like(sig.w)
    fo = _otolith(oto.K, oto.tL_s, oto.tS_s, oto.tA_s, dt)
    for i in range(3):
        f_hat[:, i] = fo.filter(sig.f[:, i], u0=sig.f[0, i])
        fc = _canal(cfg.canal.tL_s[i], cfg.canal.tS_s, cfg.canal.tA_s, dt)
        w_hat[:, i] = fc.filter(sig.w[:, i], u0=sig.w[0, i])
    return Signals(t=sig.t, f=f_hat, w=w_hat)


def _delay(a: np.ndarray, b: np.ndarray, dt: float, max_lag_s: float = 1.0) -> float:
    """Lag [s] of b behind a that maximises their cross-correlation, within +-max_lag_s."""
    a = a - a.mean()
    b = b - b.mean()
    if np.std(a) < 1e-12 or np.std(b) < 1e-12:
        return 0.0
    n = len(a)
    m = int(max_lag_s / dt)
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    xc = np.fft.irfft(np.fft.rfft(b, nfft) * np.conj(np.fft.rfft(a, nfft)), nfft)
    lags = np.concatenate([np.arange(0, m + 1), np.arange(-m, 0)])
    vals = np.concatenate([xc[: m + 1], xc[-m:]])
    return float(lags[int(np.argmax(vals))] * dt)


def axis_metrics(veh: np.ndarray, cock: np.ndarray, threshold: float, dt: float) -> dict[str, float]:
    """RMSE, correlation, false-cue fraction (opposite sign, both above threshold), delay."""
    err = cock - veh
    sv, sc = np.std(veh), np.std(cock)
    corr = float(np.corrcoef(veh, cock)[0, 1]) if sv > 1e-12 and sc > 1e-12 else float("nan")
    false = (np.sign(veh) != np.sign(cock)) & (np.abs(veh) > threshold) & (np.abs(cock) > threshold)
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "correlation": corr,
        "false_cue_fraction": float(np.mean(false)),
        "false_cue_s": false_cue_time(veh, cock, threshold, dt),
        "delay_s": _delay(veh, cock, dt),
    }


def false_cue_mask(veh: np.ndarray, cock: np.ndarray, threshold: float) -> np.ndarray:
    """Where the cockpit gives a false cue: its perceived signal is above threshold where the
    vehicle's is not, or both are above it with opposite signs."""
    c_on = np.abs(cock) > threshold
    v_on = np.abs(veh) > threshold
    return c_on & (~v_on | (np.sign(veh) != np.sign(cock)))


def false_cue_time(veh: np.ndarray, cock: np.ndarray, threshold: float, dt: float) -> float:
    """Time [s] with a false cue (:func:`false_cue_mask`), samples dt [s] apart."""
    return float(np.count_nonzero(false_cue_mask(veh, cock, threshold)) * dt)


#: The axes the false-cue total of :func:`summary` counts: x and y force, the three rates
FALSE_CUE_AXES = ("f_x", "f_y", "w_roll", "w_pitch", "w_yaw")


def summary(pv: Signals, pc: Signals, cfg: PerceptionConfig, dt: float) -> dict[str, float]:
    """Whole-flight figures of perceived vehicle (pv) against perceived cockpit (pc) motion.

    * angular_rmse_rad_s = sqrt(mean_k |w_hat_C - w_hat_B|^2) over the three axes;
    * direction_rmse_deg = sqrt(mean_k angle(f_hat_C, f_hat_B)^2), the angle between the
      perceived specific force vectors (where "down" seems to be);
    * false_cue_s: the sum over x and y force and the three rates of the time with a false
      cue (thresholds ``perception.otolith.threshold_m_s2``, ``canal.threshold_deg_s``).
    """
    dw = pc.w - pv.w
    cosang = np.einsum("ki,ki->k", pv.f, pc.f) / np.maximum(
        np.linalg.norm(pv.f, axis=1) * np.linalg.norm(pc.f, axis=1), 1e-12)
    ang = np.arccos(np.clip(cosang, -1.0, 1.0))
    th_f = cfg.otolith.threshold_m_s2
    th_w = np.radians(cfg.canal.threshold_deg_s)
    per = {f"f_{AXES[i]}": false_cue_time(pv.f[:, i], pc.f[:, i], th_f, dt) for i in range(2)}
    per |= {f"w_{ROT_AXES[i]}": false_cue_time(pv.w[:, i], pc.w[:, i], th_w, dt) for i in range(3)}
    out = {
        "angular_rmse_rad_s": float(np.sqrt(np.mean(np.einsum("ki,ki->k", dw, dw)))),
        "direction_rmse_deg": float(np.degrees(np.sqrt(np.mean(ang**2)))),
        "false_cue_s": float(sum(per.values())),
    }
    out |= {f"false_cue_{k}_s": v for k, v in per.items()}
    return out


def evaluate(cfg: PlatformConfig, rec: VehicleRecording, out: np.ndarray) -> dict:
    """Perceived vehicle against perceived cockpit motion, per axis, and workspace use."""
    dt = 1.0 / cfg.rates.control_hz
    t = out[:, 0]
    pv = perceived(vehicle_signals(rec, t), cfg.perception, dt)
    pc = perceived(cockpit_signals(out), cfg.perception, dt)
    th_f = cfg.perception.otolith.threshold_m_s2
    th_w = np.radians(cfg.perception.canal.threshold_deg_s)
    lim = cfg.gantry.limits
    ws = {}
    for i, ax in enumerate(AXES):
        ws[ax] = {
            "peak_position_fraction": float(np.max(np.abs(out[:, 1 + C_P + i])) / lim.position_m[i]),
            "peak_velocity_fraction": float(np.max(np.abs(out[:, 1 + C_V + i])) / lim.velocity_m_s[i]),
            "peak_acceleration_fraction": float(np.max(np.abs(out[:, 1 + C_A + i])) / lim.acceleration_m_s2[i]),
            # time [s] within 5 % of the stroke's end (where the braking curve holds it)
            "at_stroke_end_s": float(np.count_nonzero(np.abs(out[:, 1 + C_P + i]) > 0.95 * lim.position_m[i]) * dt),
        }
    return {
        "specific_force": {ax: axis_metrics(pv.f[:, i], pc.f[:, i], th_f, dt) for i, ax in enumerate(AXES)},
        "angular_velocity": {ax: axis_metrics(pv.w[:, i], pc.w[:, i], th_w, dt) for i, ax in enumerate(ROT_AXES)},
        "workspace": ws,
        "summary": summary(pv, pc, cfg.perception, dt),
        "duration_s": float(t[-1] - t[0]),
    }
