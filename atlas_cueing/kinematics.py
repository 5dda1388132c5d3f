"""Velocity kinematics of the Atlas sphere: the exact no-slip model and the paper's model.

All vectors are in the platform frame W (origin at the sphere centre, x forward, y right,
z down). Wheel speeds omega_k [rad/s] are positive when the rim at the contact moves along
the drive direction u_k. The sphere angular velocity Omega [rad/s] is expressed in W: the
Jacobian depends on design constants only, never on the sphere's orientation.

Exact model (see docs/kinematics.md). An omni-wheel grips only along its rim direction u_k;
a Mecanum wheel whose rollers sit at angle gamma_k to the wheel axis w_k grips along the
roller axis e_k = cos(gamma_k) w_k + sin(gamma_k) u_k. With no slip along e_k:

    e_k . (Omega x R_k) = omega_k r_k sin(gamma_k)  <=>  a_k . Omega = omega_k r_k sin(gamma_k),
    a_k = R_k x e_k  (the moment arm of wheel k).

So omega = G Omega with rows G_k = a_k / (r_k sin gamma_k): the inverse map, always defined
for non-zero radii (a projection of Omega on each a_k). The forward map is J = G^-1 for three
wheels, J = (G^T G)^-1 G^T (least squares) for more, whose residual is a slip indicator.

Paper model (Robinson et al., Eq. 10-14): Omega = sum_k R_k x V_k / |R|^2 with
V_k = omega_k r_z u_k, i.e. J_paper = (r_z / |R|^2) [a_1 a_2 a_3]; exact only where the
a_k are mutually orthogonal (contact latitude atan(sqrt 2) = 54.7356 deg for 120 deg rings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .config import GeometryConfig, RingGeometry

#: Smallest singular value ratio sigma_min / sigma_max below which G is taken as singular.
SINGULAR_RTOL = 1e-9
#: Two contacts closer than this fraction of the sphere radius are coincident.
COINCIDENT_RTOL = 1e-9


class SingularGeometryError(ValueError):
    """The geometry has no forward map; the message says why."""


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


@dataclass(frozen=True)
class WheelGeometry:
    """Design constants of n >= 3 wheels on one sphere, in W.

    R: (n, 3) contact points [m]; u: (n, 3) unit rim drive directions; r: (n,) wheel radii
    [m]; gamma: (n,) roller angles to the wheel axis [rad] (pi/2 is an omni-wheel).
    ``ring`` keeps the paper's parameters when the geometry came from one.
    """

    R: np.ndarray
    u: np.ndarray
    r: np.ndarray
    gamma: np.ndarray
    ring: RingGeometry | None = None
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def n(self) -> int:
        return int(self.R.shape[0])

    @property
    def sphere_radius(self) -> float:
        """|R| [m], common to all contacts."""
        return float(np.linalg.norm(self.R[0]))

    @property
    def w(self) -> np.ndarray:
        """Unit wheel axes w_k = n_k x u_k (n_k the outward normal at the contact)."""
        return _unit(np.cross(_unit(self.R), self.u))

    @property
    def e(self) -> np.ndarray:
        """Unit roller axes, the direction each wheel grips: e_k = cos g_k w_k + sin g_k u_k."""
        g = self.gamma[:, None]
        return np.cos(g) * self.w + np.sin(g) * self.u

    @property
    def a(self) -> np.ndarray:
        """Moment arms a_k = R_k x e_k, (n, 3) [m]."""
        return np.cross(self.R, self.e)

    @property
    def drive_gain(self) -> np.ndarray:
        """r_k sin(gamma_k) [m]: surface speed along e_k per unit wheel speed."""
        return self.r * np.sin(self.gamma)

    @property
    def G(self) -> np.ndarray:
        """Inverse Jacobian (n, 3): omega = G Omega. Rows a_k / (r_k sin gamma_k).

        Raises SingularGeometryError when a wheel has zero radius or zero roller angle (it
        then transmits nothing and no finite wheel speed drives the sphere).
        """
        if "G" not in self._cache:
            d = self.drive_gain
            bad = np.flatnonzero(np.abs(d) <= 1e-15)
            if bad.size:
                raise SingularGeometryError(
                    "; ".join(_wheel_transmits_nothing(int(k), self) for k in bad)
                )
            # omega_k = a_k . Omega / (r_k sin gamma_k)
            self._cache["G"] = self.a / d[:, None]
        return self._cache["G"]


def ring_geometry(ring: RingGeometry) -> WheelGeometry:
    """The paper's ring layout (Eq. 8-9) as a :class:`WheelGeometry`.

    R_k = [cos b_k R1X, -sin b_k R1X, R1Z];  u_k = [-sin b_k, -cos b_k, 0].
    """
    b = np.radians(np.asarray(ring.beta_deg, dtype=float))
    R = np.stack([np.cos(b) * ring.r1x, -np.sin(b) * ring.r1x, np.full_like(b, ring.r1z)], axis=1)
    u = np.stack([-np.sin(b), -np.cos(b), np.zeros_like(b)], axis=1)
    n = len(b)
    return WheelGeometry(
        R=R,
        u=u,
        r=np.full(n, ring.rz),
        gamma=np.full(n, math.radians(ring.roller_angle_deg)),
        ring=ring,
    )


def geometry_from_config(cfg: GeometryConfig) -> WheelGeometry:
    """Build the design constants from the validated ``geometry:`` section."""
    if cfg.ring is not None:
        return ring_geometry(cfg.ring)
    assert cfg.wheels is not None
    return WheelGeometry(
        R=np.array([w.contact for w in cfg.wheels], dtype=float),
        u=_unit(np.array([w.drive for w in cfg.wheels], dtype=float)),
        r=np.array([w.radius for w in cfg.wheels], dtype=float),
        gamma=np.radians(np.array([w.roller_angle_deg for w in cfg.wheels], dtype=float)),
    )


# ---------------------------------------------------------------------------------------
# Exact model
# ---------------------------------------------------------------------------------------


def wheel_speeds(geom: WheelGeometry, Omega: np.ndarray) -> np.ndarray:
    """Exact inverse kinematics: wheel speeds [rad/s] for a sphere rate Omega [rad/s] in W.

    omega = G Omega; accepts (3,) or (m, 3) and returns (n,) or (m, n).
    """
    return np.asarray(Omega, dtype=float) @ geom.G.T


def jacobian(geom: WheelGeometry) -> np.ndarray:
    """Exact forward Jacobian J (3, n): Omega = J omega (least squares for n > 3)."""
    analysis = analyse(geom)
    if analysis.singular:
        raise SingularGeometryError("no forward map: " + "; ".join(analysis.reasons))
    G = geom.G
    if geom.n == 3:
        return np.linalg.inv(G)
    # J = (G^T G)^-1 G^T
    return np.linalg.solve(G.T @ G, G.T)


@dataclass(frozen=True)
class ForwardResult:
    """Sphere rate Omega [rad/s] in W from measured wheel speeds, with the slip residual.

    residual: omega - G Omega (n,) [rad/s], zero for n = 3; its norm is the part of the wheel
    speeds no rigid sphere motion explains (slip, or a wheel-speed fault).
    """

    Omega: np.ndarray
    residual: np.ndarray

    @property
    def slip_indicator(self) -> float:
        return float(np.linalg.norm(self.residual))


def sphere_rate(geom: WheelGeometry, omega: np.ndarray) -> ForwardResult:
    """Exact forward kinematics by solve (n = 3) or least squares (n > 3)."""
    omega = np.asarray(omega, dtype=float)
    Omega = jacobian(geom) @ omega
    return ForwardResult(Omega=Omega, residual=omega - geom.G @ Omega)


def wheel_torques(geom: WheelGeometry, moment: np.ndarray) -> np.ndarray:
    """Static map: wheel torques [N m] that deliver a moment [N m] on the sphere, in W.

    Power balance with ideal contacts, tau . omega = M . Omega for every Omega, gives
    G^T tau = M; the minimum-norm solution is tau = J^T M (J_omega = J_tau^T).
    """
    return jacobian(geom).T @ np.asarray(moment, dtype=float)


# ---------------------------------------------------------------------------------------
# Paper model (3-wheel rings only)
# ---------------------------------------------------------------------------------------


def paper_jacobian(geom: WheelGeometry) -> np.ndarray:
    """Eq. 10-12: J_paper = sum over k of R_k x (r_z u_k) / |R|^2, a column per wheel.

    With b_1 = 0 this is Eq. 12 term for term (tests check it against the printed matrix).
    """
    if geom.ring is None or geom.n != 3:
        raise ValueError("the paper's model is defined for a 3-wheel ring layout only")
    rho2 = geom.sphere_radius**2
    if rho2 == 0:
        raise SingularGeometryError("sphere radius is zero: Eq. 10 divides by |R|^2")
    # Omega_k = R_k x V_k / |R|^2, V_k = omega_k r_z u_k   (Eq. 10, 5-7)
    cols = np.cross(geom.R, geom.u) * geom.r[:, None] / rho2
    return cols.T


def paper_eq12(beta2: float, beta3: float, r1x: float, r1z: float, rz: float) -> np.ndarray:
    """Eq. 12 exactly as printed (b_1 = 0), angles in radians."""
    rho2 = r1x**2 + r1z**2
    c2, c3, s2, s3 = math.cos(beta2), math.cos(beta3), math.sin(beta2), math.sin(beta3)
    return (rz / rho2) * np.array(
        [[r1z, r1z * c2, r1z * c3], [0.0, -r1z * s2, -r1z * s3], [-r1x, -r1x, -r1x]]
    )


def paper_eq14(beta2: float, beta3: float, r1x: float, r1z: float, rz: float) -> float:
    """Eq. 14: det J = -(r_z^3 R1Z^2 R1X / |R|^6)(sin b3 - sin b2 + sin(b2 - b3))."""
    rho6 = (r1x**2 + r1z**2) ** 3
    trig = -math.sin(beta2) + math.sin(beta3) - math.cos(beta2) * math.sin(beta3) + math.cos(beta3) * math.sin(beta2)
    return -(rz**3 * r1z**2 * r1x / rho6) * trig


# ---------------------------------------------------------------------------------------
# Analysis
# ---------------------------------------------------------------------------------------


def _wheel_transmits_nothing(k: int, geom: WheelGeometry) -> str:
    if geom.r[k] <= 0:
        return f"wheel {k}: zero wheel radius: its rotation produces no surface speed (give it a radius > 0)"
    return (
        f"wheel {k}: roller angle 0 deg: rollers along the wheel axis let the sphere slide freely "
        "and transmit no drive (use a roller angle > 0; 90 deg is an omni-wheel, 45 deg a Mecanum wheel)"
    )


@dataclass(frozen=True)
class Analysis:
    """Architecture-singularity analysis of a geometry.

    singular_values: of the moment-arm matrix G (rad/s of wheel per rad/s of sphere);
    condition_number: sigma_max / sigma_min of G (1 is isotropic; None when infinite);
    det: det J of the exact forward map (n = 3 only; None otherwise or when singular).
    """

    singular: bool
    reasons: list[str]
    condition_number: float | None
    det: float | None
    singular_values: np.ndarray
    rank: int


def analyse(geom: WheelGeometry) -> Analysis:
    """Determinant, condition number, singular flag and reasons a designer can act on."""
    if "analysis" in geom._cache:
        return geom._cache["analysis"]
    reasons: list[str] = []
    rho = geom.sphere_radius
    if rho <= 1e-12:
        reasons.append("sphere radius is zero: contacts at the sphere centre have no moment arm")
    for k in range(geom.n):
        if abs(geom.drive_gain[k]) <= 1e-15:
            reasons.append(_wheel_transmits_nothing(k, geom))
    # Arms without the wheel-radius scaling, so the rank test works even with r_k = 0.
    arms = geom.a
    s = np.linalg.svd(arms, compute_uv=False)
    smax = float(s[0]) if s.size else 0.0
    rank = int(np.sum(s > SINGULAR_RTOL * smax)) if smax > 0 else 0
    singular = bool(reasons) or rank < 3

    if singular and rho > 1e-12:
        reasons.extend(_coincident_reasons(geom))
        reasons.extend(_great_circle_reasons(geom))
        if not reasons:
            _, _, vt = np.linalg.svd(arms)
            axis = vt[-1]
            reasons.append(
                f"rank deficiency: the moment arms a_k = R_k x e_k span only {rank} dimension(s); "
                f"no wheel can drive the sphere about axis {np.round(axis, 4).tolist()} "
                "(move or turn a wheel so that its arm has a component along it)"
            )

    cond: float | None = None
    det: float | None = None
    if not singular:
        sg = np.linalg.svd(geom.G, compute_uv=False)
        cond = float(sg[0] / sg[-1])
        if geom.n == 3:
            det = float(1.0 / np.linalg.det(geom.G))
        s = sg
    result = Analysis(singular=singular, reasons=reasons, condition_number=cond, det=det,
                      singular_values=np.asarray(s), rank=rank)
    geom._cache["analysis"] = result
    return result


def _coincident_reasons(geom: WheelGeometry) -> list[str]:
    out = []
    tol = COINCIDENT_RTOL * geom.sphere_radius
    for i in range(geom.n):
        for j in range(i + 1, geom.n):
            if np.linalg.norm(geom.R[i] - geom.R[j]) <= tol:
                where = ""
                if geom.ring is not None:
                    bi, bj = geom.ring.beta_deg[i], geom.ring.beta_deg[j]
                    where = f" (beta_{i + 1} = {bi:g} deg, beta_{j + 1} = {bj:g} deg are the same azimuth)"
                    if geom.ring.r1x == 0:
                        where = " (R1X = 0: every contact is at the pole)"
                out.append(
                    f"wheels {i} and {j}: coincident contacts at {np.round(geom.R[i], 6).tolist()}{where}; "
                    "they drive the same surface point and cannot set independent speeds (separate them)"
                )
    return out


def _great_circle_reasons(geom: WheelGeometry) -> list[str]:
    """All contacts and grip directions on one great circle: every arm is along its axis."""
    pts = np.vstack([geom.R, geom.e])
    _, s, vt = np.linalg.svd(pts)
    if s[-1] > 1e-9 * max(s[0], 1e-300):
        return []
    axis = vt[-1]
    if geom.ring is not None and abs(geom.ring.r1z) <= 1e-12 * max(geom.sphere_radius, 1e-300):
        return [
            "contacts on the equator (R1Z = 0): every wheel drives the sphere about the Z axis only, "
            "so roll and pitch cannot be produced (move the contact circle above or below the equator)"
        ]
    return [
        f"all contacts and grip directions lie on one great circle (the equator of axis "
        f"{np.round(axis, 4).tolist()}): every wheel drives about that axis only (move contacts off it)"
    ]


# ---------------------------------------------------------------------------------------
# Reports and sweeps
# ---------------------------------------------------------------------------------------


def _matrix(m: np.ndarray | None) -> list[list[float]] | None:
    return None if m is None else [[float(x) for x in row] for row in np.asarray(m)]


def report(geom: WheelGeometry) -> dict:
    """The ``kinematics report --json`` object (a contract: keys are fixed)."""
    an = analyse(geom)
    try:
        inv = geom.G
    except SingularGeometryError:
        inv = None
    jac = None if an.singular else jacobian(geom)
    paper = None
    if geom.ring is not None and geom.n == 3:
        pj = paper_jacobian(geom) if geom.sphere_radius > 0 else np.zeros((3, 3))
        pdet = float(np.linalg.det(pj))
        pinv = None
        if abs(pdet) > 1e-300 and np.linalg.cond(pj) < 1 / SINGULAR_RTOL:
            pinv = np.linalg.inv(pj)
        paper = {"jacobian": _matrix(pj), "inverse_jacobian": _matrix(pinv), "det": pdet}
    return {
        "n_wheels": geom.n,
        "jacobian": _matrix(jac),
        "inverse_jacobian": _matrix(inv),
        "det": an.det if geom.n == 3 else None,
        "condition_number": an.condition_number,
        "singular": an.singular,
        "singularity_reasons": list(an.reasons),
        "paper": paper,
    }


def fibonacci_sphere(m: int) -> np.ndarray:
    """m near-uniform unit vectors (golden-angle spiral), (m, 3)."""
    i = np.arange(m) + 0.5
    z = 1 - 2 * i / m
    phi = math.pi * (3 - math.sqrt(5)) * i
    rxy = np.sqrt(1 - z * z)
    return np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1)


def paper_direction_error(geom: WheelGeometry, samples: int = 4000) -> tuple[float, float, float]:
    """Drive the sphere with the paper's J^-1 and let the exact model respond.

    M = J_exact J_paper^-1 maps commanded to achieved Omega. Returns the worst angle between
    commanded and achieved [deg] over all directions, and the speed ratio range
    (sigma_min, sigma_max of M).
    """
    from scipy.optimize import minimize

    M = jacobian(geom) @ np.linalg.inv(paper_jacobian(geom))

    def err(v: np.ndarray) -> float:
        v = v / np.linalg.norm(v)
        w = M @ v
        return -math.atan2(np.linalg.norm(np.cross(v, w)), float(v @ w))

    dirs = fibonacci_sphere(samples)
    out = dirs @ M.T
    ang = np.arctan2(np.linalg.norm(np.cross(dirs, out), axis=1), np.sum(dirs * out, axis=1))
    best = -float(ang.max())
    for k in np.argsort(ang)[-3:]:
        res = minimize(err, dirs[k], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12})
        best = min(best, float(res.fun))
    sv = np.linalg.svd(M, compute_uv=False)
    return math.degrees(-best), float(sv[-1]), float(sv[0])


def latitude_sweep(ring: RingGeometry, latitudes_deg: np.ndarray) -> dict[str, np.ndarray]:
    """Determinant, condition number and the paper model's error against contact latitude.

    Latitude lam is measured from the equator towards the contacts' side (the sign of R1Z is
    kept); |R|, the azimuths, the wheel radius and the roller angle are those of ``ring``.
    """
    rho = math.hypot(ring.r1x, ring.r1z)
    side = -1.0 if ring.r1z <= 0 else 1.0
    cols: dict[str, list[float]] = {k: [] for k in (
        "latitude_deg", "det_exact", "det_paper", "condition_number_exact", "condition_number_paper",
        "paper_worst_direction_error_deg", "paper_speed_ratio_min", "paper_speed_ratio_max")}
    for lam in latitudes_deg:
        lr = math.radians(float(lam))
        g = ring_geometry(ring.model_copy(update={"r1x": rho * math.cos(lr), "r1z": side * rho * math.sin(lr)}))
        an = analyse(g)
        cols["latitude_deg"].append(float(lam))
        cols["det_exact"].append(an.det if an.det is not None else 0.0)
        cols["condition_number_exact"].append(an.condition_number or math.inf)
        if len(ring.beta_deg) == 3:
            pj = paper_jacobian(g)
            cols["det_paper"].append(float(np.linalg.det(pj)))
            cols["condition_number_paper"].append(float(np.linalg.cond(pj)))
            if an.singular:
                e, lo, hi = math.nan, math.nan, math.nan
            else:
                e, lo, hi = paper_direction_error(g)
        else:
            cols["det_paper"].append(math.nan)
            cols["condition_number_paper"].append(math.nan)
            e, lo, hi = math.nan, math.nan, math.nan
        cols["paper_worst_direction_error_deg"].append(e)
        cols["paper_speed_ratio_min"].append(lo)
        cols["paper_speed_ratio_max"].append(hi)
    return {k: np.asarray(v) for k, v in cols.items()}
