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


def perceived(sig: Signals, cfg: PerceptionConfig, dt: float) -> Signals:
    """Run the otolith and canal models over a whole signal (scipy lfilter), starting in
    steady state on the first sample."""
    oto = cfg.otolith
    f_hat = np.empty_like(sig.f)
    w_hat = np.empty_like(sig.w)
    for i in range(3):
        fo = flt.discretise(flt.otolith(oto.K, oto.tL_s, oto.tS_s, oto.tA_s), dt, "tustin", None)
        f_hat[:, i] = fo.filter(sig.f[:, i], u0=sig.f[0, i])
        fc = flt.discretise(flt.canal(cfg.canal.tL_s[i], cfg.canal.tS_s, cfg.canal.tA_s), dt, "tustin", None)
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
        "delay_s": _delay(veh, cock, dt),
    }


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
        }
    return {
        "specific_force": {ax: axis_metrics(pv.f[:, i], pc.f[:, i], th_f, dt) for i, ax in enumerate(AXES)},
        "angular_velocity": {ax: axis_metrics(pv.w[:, i], pc.w[:, i], th_w, dt) for i, ax in enumerate(ROT_AXES)},
        "workspace": ws,
        "duration_s": float(t[-1] - t[0]),
    }
