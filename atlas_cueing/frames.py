"""Frames, units and quaternion conventions: stated once, here.

* Platform frame W: origin at the sphere centre with the gantry at home; x forward,
  y right, z down. Gravity g_W = [0, 0, +G0] m/s^2.
* Vehicle body frame B and cockpit frame C: x forward, y right, z down.
* Specific force f = a - g [m/s^2], in body axes; level unaccelerated flight reads
  f_B = [0, 0, -G0].
* Quaternions are unit, **scalar first** [w, x, y, z], Hamilton product. q_AB rotates
  vectors expressed in B into A: v_A = q_AB v_B q_AB^*.
* Euler angles (phi, theta, psi) [rad] are aerospace Z-Y-X angles and appear only at the
  edges (CSV input, reports), converted with scipy's Rotation.

The small functions below are compiled with numba so that the per-tick core can call them;
they also run from Python (they take and return float64 arrays).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from .jit import compiled

#: Standard gravity [m/s^2].
G0 = 9.80665
#: Gravity in W (z down) [m/s^2].
G_W = np.array([0.0, 0.0, G0])


# The compiled helpers take arrays or tuples and return tuples, so that the per-tick core
# keeps quaternions and vectors in registers instead of allocating arrays.


@compiled
def qmul(p, q) -> tuple[float, float, float, float]:
    """Hamilton product p q (scalar first)."""
    return (
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    )


@compiled
def qrotate(q, v) -> tuple[float, float, float]:
    """v' = q v q^*  (rotates a vector expressed in B into A for q = q_AB)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    # t = 2 (q_vec x v);  v' = v + w t + q_vec x t
    tx = 2.0 * (y * v[2] - z * v[1])
    ty = 2.0 * (z * v[0] - x * v[2])
    tz = 2.0 * (x * v[1] - y * v[0])
    return (
        v[0] + w * tx + (y * tz - z * ty),
        v[1] + w * ty + (z * tx - x * tz),
        v[2] + w * tz + (x * ty - y * tx),
    )


@compiled
def qrotate_inv(q, v) -> tuple[float, float, float]:
    """q^* v q: a vector in A expressed in B, for q = q_AB."""
    return qrotate((q[0], -q[1], -q[2], -q[3]), v)


@compiled
def qexp(rv) -> tuple[float, float, float, float]:
    """Unit quaternion of the rotation vector rv [rad] (axis * angle)."""
    th2 = rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2]
    if th2 < 1e-6:
        # Small angles (every per-tick rotation): the series of cos(th/2) and sin(th/2)/th
        # to th^4, exact to ~1e-19 for th < 1e-3 rad, and no trigonometric calls.
        w = 1.0 - th2 / 8.0 + th2 * th2 / 384.0
        k = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0
    else:
        th = math.sqrt(th2)
        w = math.cos(0.5 * th)
        k = math.sin(0.5 * th) / th
    return (w, k * rv[0], k * rv[1], k * rv[2])


@compiled
def qlog(q) -> tuple[float, float, float]:
    """Rotation vector [rad] of a unit quaternion, angle in [0, pi] (shortest rotation)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s2 = x * x + y * y + z * z
    if s2 < 1e-8 * w * w:
        # Small angles: 2 atan(r)/s with r = s/w, to r^4 (exact to ~1e-25 for r < 1e-4).
        r2 = s2 / (w * w)
        k = (2.0 / w) * (1.0 - r2 / 3.0 + r2 * r2 / 5.0)
    else:
        s = math.sqrt(s2)
        k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


@compiled
def qnormalize(q) -> tuple[float, float, float, float]:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


@compiled
def rotation_between(a, b, fallback_axis) -> tuple[float, float, float]:
    """Rotation vector [rad] of the shortest rotation taking unit a onto unit b.

    For antipodal a, b the axis is the part of ``fallback_axis`` perpendicular to a.
    """
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    cx = a[1] * b[2] - a[2] * b[1]
    cy = a[2] * b[0] - a[0] * b[2]
    cz = a[0] * b[1] - a[1] * b[0]
    s = math.sqrt(cx * cx + cy * cy + cz * cz)
    ang = math.atan2(s, c)
    if s > 1e-9:
        k = ang / s
        return (k * cx, k * cy, k * cz)
    if c > 0.0:
        return (0.0, 0.0, 0.0)
    # Antipodal: rotate by pi about the fallback axis made perpendicular to a.
    d = fallback_axis[0] * a[0] + fallback_axis[1] * a[1] + fallback_axis[2] * a[2]
    px = fallback_axis[0] - d * a[0]
    py = fallback_axis[1] - d * a[1]
    pz = fallback_axis[2] - d * a[2]
    pn = math.sqrt(px * px + py * py + pz * pz)
    if pn < 1e-9:  # fallback parallel to a: any perpendicular
        if abs(a[0]) < 0.9:
            px, py, pz = 0.0, -a[2], a[1]
        else:
            px, py, pz = -a[2], 0.0, a[0]
        pn = math.sqrt(px * px + py * py + pz * pz)
    return (math.pi * px / pn, math.pi * py / pn, math.pi * pz / pn)


# -- Edges: Euler angles via scipy ----------------------------------------------------------


def quaternion_from_euler(phi: np.ndarray, theta: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """q_NB (scalar first) from aerospace Z-Y-X Euler angles [rad]; shape (..., 4)."""
    r = Rotation.from_euler("ZYX", np.stack(np.broadcast_arrays(psi, theta, phi), axis=-1))
    xyzw = r.as_quat()
    return np.concatenate([xyzw[..., 3:4], xyzw[..., :3]], axis=-1)


def euler_from_quaternion(q: np.ndarray) -> np.ndarray:
    """(phi, theta, psi) [rad] from scalar-first quaternions, shape (..., 3)."""
    q = np.asarray(q, dtype=float)
    r = Rotation.from_quat(np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1))
    zyx = r.as_euler("ZYX")
    return zyx[..., ::-1]


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """3x3 matrix of a scalar-first quaternion (for tests and reports)."""
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)).as_matrix()
