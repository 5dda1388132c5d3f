"""Bringing the platform to rest: the e-stop and the drives' watchdog share this.

Gantry, per axis: ``workspace.follow_axis`` towards "stop here" (v = 0, a = 0), which
decelerates at the acceleration limit after a jerk-limited onset and never leaves the
stroke. Sphere: Omega shrinks towards zero, direction kept, at the wheels' acceleration
limit. The attitude is integrated from Omega, so the state stays one consistent motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PlatformConfig
from .frames import qexp, qmul, qnormalize
from .kinematics import geometry_from_config
from .workspace import follow_axis


@dataclass
class PlatformState:
    """Where the drives are: gantry p [m], v [m/s], a [m/s^2] in W; q_WC; Omega [rad/s] in W."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    q: np.ndarray
    Omega: np.ndarray

    @classmethod
    def home(cls) -> PlatformState:
        return cls(np.zeros(3), np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))

    def at_rest(self, tol: float = 1e-6) -> bool:
        return bool(np.abs(self.v).max() < tol and np.abs(self.a).max() < tol and np.abs(self.Omega).max() < tol)

    def as_dict(self) -> dict:
        return {"p": self.p.tolist(), "v": self.v.tolist(), "a": self.a.tolist(), "q_WC": self.q.tolist(),
                "Omega": self.Omega.tolist()}


class Limits:
    """The limits of one platform, as arrays, and its inverse kinematics G."""

    def __init__(self, cfg: PlatformConfig) -> None:
        lim = cfg.gantry.limits
        self.P, self.V = np.array(lim.position_m), np.array(lim.velocity_m_s)
        self.A, self.J = np.array(lim.acceleration_m_s2), np.array(lim.jerk_m_s3)
        wn = cfg.gantry.track_wn_rad_s
        self.kp, self.kv = wn * wn, 2.0 * wn
        self.dt = 1.0 / cfg.rates.control_hz
        self.G = geometry_from_config(cfg.geometry).G
        self.max_wheel_speed = cfg.drives.max_wheel_speed_rad_s
        self.max_wheel_accel = cfg.drives.max_wheel_accel_rad_s2

    def follow(self, s: PlatformState, p_c, v_c, a_c) -> None:
        """Gantry: one drive-side tick towards a commanded (p, v, a), in place."""
        for i in range(3):
            s.p[i], s.v[i], s.a[i], _ = follow_axis(s.p[i], s.v[i], s.a[i], p_c[i], v_c[i], a_c[i],
                                                    self.P[i], self.V[i], self.A[i], self.J[i],
                                                    self.kp, self.kv, self.dt)

    def limit_sphere_rate(self, Omega_prev: np.ndarray, Omega_c: np.ndarray) -> tuple[np.ndarray, bool]:
        """Omega within the wheels' acceleration and speed limits, its direction kept
        (wheels are never limited one by one, which would make them fight)."""
        dOm = Omega_c - Omega_prev
        acc = np.abs(self.G @ dOm).max() / self.dt
        limited = False
        if acc > self.max_wheel_accel:
            dOm = dOm * (self.max_wheel_accel / acc)
            limited = True
        Om = Omega_prev + dOm
        speed = np.abs(self.G @ Om).max()
        if speed > self.max_wheel_speed:
            Om = Om * (self.max_wheel_speed / speed)
            limited = True
        return Om, limited

    def brake(self, s: PlatformState) -> None:
        """One tick of bringing the platform to rest, in place."""
        self.follow(s, s.p.copy(), np.zeros(3), np.zeros(3))
        s.Omega, _ = self.limit_sphere_rate(s.Omega, np.zeros(3))
        if np.abs(s.Omega).max() < 1e-12:
            s.Omega = np.zeros(3)
        s.q = integrate_attitude(s.q, s.Omega, self.dt)


def integrate_attitude(q: np.ndarray, Omega_W: np.ndarray, dt: float) -> np.ndarray:
    """q_WC after turning at Omega (in W) for dt: exp(Omega dt) q."""
    return np.array(qnormalize(qmul(qexp(tuple(Omega_W * dt)), tuple(q))))
