"""Test manoeuvres: physically consistent vehicle motion for cueing tests and demos.

Each manoeuvre gives the vehicle's attitude q_NB (N: north-east-down, the vehicle's
world; B: body, x fwd, y right, z down), body rates w_B [rad/s] consistent with it, and
specific force f_B = R_BN (a_N - g_N) [m/s^2] from its inertial acceleration a_N (or
given directly where the manoeuvre is defined by what the pilot feels: a 1 g roll).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the engine (python-control) is imported when a manoeuvre is made, not for its name
    from .engine import VehicleRecording
from .frames import G0, euler_from_quaternion, quaternion_from_euler, rotation_matrix

G_N = np.array([0.0, 0.0, G0])


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero slope at both ends (cosine ramp), x clipped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(math.pi * x)


def _bump_integral(t: np.ndarray, t0: float, T: float, total: float) -> tuple[np.ndarray, np.ndarray]:
    """A rate bump (1 - cos) over [t0, t0 + T] whose integral is ``total``: (angle, rate)."""
    tau = np.clip(t - t0, 0.0, T)
    inside = (t >= t0) & (t <= t0 + T)
    rate = np.where(inside, (total / T) * (1 - np.cos(2 * math.pi * tau / T)), 0.0)
    angle = (total / T) * (tau - T / (2 * math.pi) * np.sin(2 * math.pi * tau / T))
    return angle, rate


def _specific_force(q_NB: np.ndarray, a_N: np.ndarray) -> np.ndarray:
    """f_B = R_BN (a_N - g_N)."""
    R_NB = rotation_matrix(q_NB)
    return np.einsum("kji,kj->ki", R_NB, a_N - G_N)


def _about_body_axis(angle: np.ndarray, axis: int) -> np.ndarray:
    rv = np.zeros((len(angle), 3))
    rv[:, axis] = angle
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_rotvec(rv).as_quat()
    return np.column_stack([xyzw[:, 3], xyzw[:, :3]])


def rest(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    return q, np.zeros((len(t), 3)), _specific_force(q, np.zeros((len(t), 3)))


def surge_step(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """0.3 g forward from t = 2 s to 22 s (50 ms ramps), level."""
    a = 0.3 * G0 * (_smoothstep((t - 2.0) / 0.05) - _smoothstep((t - 22.0) / 0.05))
    q, w, _ = rest(t)
    a_N = np.column_stack([a, np.zeros_like(t), np.zeros_like(t)])
    return q, w, _specific_force(q, a_N)


def coordinated_turn(t: np.ndarray, bank_deg: float = 30.0, V: float = 60.0):
    """Roll into a 30 deg coordinated level turn at 60 m/s, hold, roll out."""
    phi = math.radians(bank_deg) * (_smoothstep((t - 2.0) / 3.0) - _smoothstep((t - 35.0) / 3.0))
    dt = np.gradient(t)
    phid = np.gradient(phi) / dt
    psid = G0 * np.tan(phi) / V  # level coordinated turn: tan(phi) = V psi_dot / g
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (psid[1:] + psid[:-1]) * np.diff(t))])
    q = quaternion_from_euler(phi, np.zeros_like(t), psi)
    # Euler kinematics with theta = 0: p = phi_dot, q = psi_dot sin(phi), r = psi_dot cos(phi)
    w = np.column_stack([phid, psid * np.sin(phi), psid * np.cos(phi)])
    a_N = V * psid[:, None] * np.column_stack([-np.sin(psi), np.cos(psi), np.zeros_like(t)])
    return q, w, _specific_force(q, a_N)


def yaw_spin(t: np.ndarray, rate: float = 1.5):
    """Spin up to 1.5 rad/s about the vertical over 3 s, hold 30 s, spin down."""
    r = rate * (_smoothstep((t - 2.0) / 3.0) - _smoothstep((t - 35.0) / 3.0))
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(t))])
    q = _about_body_axis(psi, 2)
    w = np.column_stack([np.zeros_like(t), np.zeros_like(t), r])
    return q, w, _specific_force(q, np.zeros((len(t), 3)))


def aileron_roll(t: np.ndarray, T: float = 5.0):
    """A 360 deg roll in 5 s flown at 1 g: the pilot is pressed into the seat throughout."""
    phi, p = _bump_integral(t, 2.0, T, 2 * math.pi)
    q = _about_body_axis(phi, 0)
    w = np.column_stack([p, np.zeros_like(t), np.zeros_like(t)])
    f = np.tile([0.0, 0.0, -G0], (len(t), 1))
    return q, w, f


def loop(t: np.ndarray, V: float = 70.0, radius: float = 150.0):
    """An inside loop at 70 m/s, radius 150 m (about 4.3 g at the bottom)."""
    T = 2 * math.pi * radius / V * 1.5  # the (1 - cos) bump peaks at twice its mean rate
    theta, qrate = _bump_integral(t, 2.0, T, 2 * math.pi)
    q = _about_body_axis(theta, 1)
    w = np.column_stack([np.zeros_like(t), qrate, np.zeros_like(t)])
    # centripetal acceleration V q towards the loop centre: body -z
    a_B = np.column_stack([np.zeros_like(t), np.zeros_like(t), -V * qrate])
    R_NB = rotation_matrix(q)
    a_N = np.einsum("kij,kj->ki", R_NB, a_B)
    return q, w, _specific_force(q, a_N)


def negative_g(t: np.ndarray):
    """Half roll to inverted level flight, held: -1 g (the pilot hangs in the straps)."""
    phi, p = _bump_integral(t, 2.0, 3.0, math.pi)
    q = _about_body_axis(phi, 0)
    w = np.column_stack([p, np.zeros_like(t), np.zeros_like(t)])
    return q, w, _specific_force(q, np.zeros((len(t), 3)))


MANEUVERS: dict[str, tuple[Callable, float]] = {
    "rest": (rest, 30.0),
    "surge_step": (surge_step, 50.0),
    "coordinated_turn": (coordinated_turn, 50.0),
    "yaw_spin": (yaw_spin, 50.0),
    "aileron_roll": (aileron_roll, 25.0),
    "loop": (loop, 35.0),
    "negative_g": (negative_g, 95.0),
}


def maneuver(name: str, rate_hz: float = 120.0, duration_s: float | None = None) -> VehicleRecording:
    """The named manoeuvre sampled at ``rate_hz``."""
    if name not in MANEUVERS:
        raise KeyError(f"unknown manoeuvre {name!r}; choose from {', '.join(MANEUVERS)}")
    fn, dur = MANEUVERS[name]
    t = np.arange(0.0, (duration_s or dur) + 1e-9, 1.0 / rate_hz)
    q, w, f = fn(t)
    from .engine import VehicleRecording

    return VehicleRecording(t=t, f_B=f, w_B=w, q_NB=q)


def euler_columns(rec: VehicleRecording) -> np.ndarray:
    """(phi, theta, psi) [rad] of a recording, psi unwrapped (continuous heading)."""
    e = euler_from_quaternion(rec.q_NB)
    e[:, 2] = np.unwrap(e[:, 2])
    e[:, 0] = np.unwrap(e[:, 0])
    return e
