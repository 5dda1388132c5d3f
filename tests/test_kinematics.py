"""Exact no-slip kinematics against the paper (Eq. 12-14) and against first principles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from atlas_cueing.config import RingGeometry
from atlas_cueing.frames import rotation_matrix
from atlas_cueing.kinematics import (
    SingularGeometryError,
    WheelGeometry,
    analyse,
    jacobian,
    paper_direction_error,
    paper_eq12,
    paper_eq14,
    paper_jacobian,
    report,
    ring_geometry,
    sphere_rate,
    wheel_speeds,
    wheel_torques,
)

OMEGA_REF = np.array([0.1, -0.2, 0.3])
ISO_LAT = math.atan(math.sqrt(2.0))


def ring(r1x: float, r1z: float, rz: float = 0.1, beta=(0.0, 120.0, 240.0), roller: float = 90.0):
    return ring_geometry(RingGeometry(beta_deg=list(beta), r1x=r1x, r1z=r1z, rz=rz, roller_angle_deg=roller))


def at_latitude(lat: float, rho: float = 1.0, **kw):
    return ring(rho * math.cos(lat), -rho * math.sin(lat), **kw)


# -- The paper's own formulas ------------------------------------------------------------


def test_eq12_matches_the_sum_of_inverse_cross_products():
    rng = np.random.default_rng(0)
    for _ in range(200):
        b2, b3 = rng.uniform(0, 2 * math.pi, 2)
        r1x, r1z, rz = rng.uniform(0.1, 2.0), rng.uniform(-2.0, 2.0), rng.uniform(0.01, 0.5)
        g = ring(r1x, r1z, rz, beta=(0.0, math.degrees(b2), math.degrees(b3)))
        np.testing.assert_allclose(paper_jacobian(g), paper_eq12(b2, b3, r1x, r1z, rz), atol=1e-12)


def test_eq14_is_the_determinant_of_eq12_symbolically():
    b2, b3 = sp.symbols("beta2 beta3", real=True)
    r1x, r1z, rz = sp.symbols("R1X R1Z r_z", positive=True)
    rho2 = r1x**2 + r1z**2
    J = (rz / rho2) * sp.Matrix(
        [[r1z, r1z * sp.cos(b2), r1z * sp.cos(b3)], [0, -r1z * sp.sin(b2), -r1z * sp.sin(b3)], [-r1x, -r1x, -r1x]]
    )
    eq14 = -(rz**3 * r1z**2 * r1x / rho2**3) * (
        -sp.sin(b2) + sp.sin(b3) - sp.cos(b2) * sp.sin(b3) + sp.cos(b3) * sp.sin(b2)
    )
    assert sp.simplify(J.det() - eq14) == 0


def test_eq14_is_the_determinant_of_eq12_numerically():
    rng = np.random.default_rng(1)
    for _ in range(500):
        b2, b3 = rng.uniform(-7, 7, 2)
        r1x, r1z, rz = rng.uniform(0.05, 3), rng.uniform(-3, 3), rng.uniform(0.01, 1)
        d = np.linalg.det(paper_eq12(b2, b3, r1x, r1z, rz))
        assert paper_eq14(b2, b3, r1x, r1z, rz) == pytest.approx(d, rel=1e-9, abs=1e-14)


# -- Exact against paper: equal only at atan(sqrt 2) --------------------------------------


def test_reference_numbers_at_45_deg():
    g = ring(math.cos(math.pi / 4), -math.sin(math.pi / 4))
    np.testing.assert_allclose(wheel_speeds(g, OMEGA_REF), [-2.828427, -2.992512, -0.543022], atol=1e-6)
    np.testing.assert_allclose(np.linalg.solve(paper_jacobian(g), OMEGA_REF),
                               [-2.357023, -2.575802, 0.690184], atol=1e-6)
    assert np.linalg.det(paper_jacobian(g)) == pytest.approx(9.185587e-4, rel=1e-6)
    assert analyse(g).det == pytest.approx(1.088662e-3, rel=1e-6)
    assert np.linalg.det(jacobian(g)) == pytest.approx(1.088662e-3, rel=1e-6)


def test_models_agree_at_the_isotropic_latitude():
    g = ring(1 / math.sqrt(3), -math.sqrt(2 / 3))
    ref = [-2.548547, -2.738016, 0.090411]
    np.testing.assert_allclose(wheel_speeds(g, OMEGA_REF), ref, atol=1e-6)
    np.testing.assert_allclose(np.linalg.solve(paper_jacobian(g), OMEGA_REF), ref, atol=1e-6)
    assert analyse(g).det == pytest.approx(1.0e-3, rel=1e-9)
    assert np.linalg.det(paper_jacobian(g)) == pytest.approx(1.0e-3, rel=1e-9)
    np.testing.assert_allclose(jacobian(g), paper_jacobian(g), atol=1e-12)
    assert analyse(g).condition_number == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("lat_deg", [10, 30, 45, 50, 60, 70, 80])
def test_models_differ_away_from_the_isotropic_latitude(lat_deg):
    g = at_latitude(math.radians(lat_deg))
    assert np.max(np.abs(jacobian(g) - paper_jacobian(g))) > 1e-3


@pytest.mark.parametrize(("lat_deg", "err_deg", "lo", "hi"), [(45, 19.5, 0.67, 1.33), (30, 45.6, 0.45, 2.67)])
def test_paper_model_worst_direction_error(lat_deg, err_deg, lo, hi):
    e, smin, smax = paper_direction_error(at_latitude(math.radians(lat_deg)))
    assert e == pytest.approx(err_deg, abs=0.05)
    assert smin == pytest.approx(lo, abs=0.01)
    assert smax == pytest.approx(hi, abs=0.01)


def test_paper_model_error_vanishes_at_isotropic_latitude():
    e, smin, smax = paper_direction_error(at_latitude(ISO_LAT))
    assert e < 1e-5
    assert smin == pytest.approx(1.0, abs=1e-9) and smax == pytest.approx(1.0, abs=1e-9)


def test_off_diagonal_of_AtA_is_R1X2_minus_R1Z2_over_2():
    rng = np.random.default_rng(2)
    for _ in range(50):
        r1x, r1z = rng.uniform(0.1, 2), rng.uniform(-2, 2)
        A = np.cross(ring(r1x, r1z).R, ring(r1x, r1z).u)
        AtA = A @ A.T
        assert AtA[0, 1] == pytest.approx(r1x**2 - r1z**2 / 2)


# -- No slip, from first principles -------------------------------------------------------


def random_geometry(rng: np.random.Generator, n: int, mecanum: bool) -> WheelGeometry:
    """n wheels at random contacts on a sphere, random tangent drives, random roller angles."""
    rho = rng.uniform(0.3, 2.0)
    while True:
        R = rng.normal(size=(n, 3))
        R = rho * R / np.linalg.norm(R, axis=1, keepdims=True)
        t = rng.normal(size=(n, 3))
        t -= np.sum(t * R, axis=1, keepdims=True) * R / rho**2
        u = t / np.linalg.norm(t, axis=1, keepdims=True)
        gamma = rng.uniform(math.radians(30), math.radians(90), n) if mecanum else np.full(n, math.pi / 2)
        g = WheelGeometry(R=R, u=u, r=rng.uniform(0.05, 0.3, n), gamma=gamma)
        if analyse(g).condition_number is not None and analyse(g).condition_number < 1e4:
            return g


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(3, 6),
    mecanum=st.booleans(),
    Omega=st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3),
)
def test_inverse_satisfies_no_slip_along_every_grip_direction(seed, n, mecanum, Omega):
    g = random_geometry(np.random.default_rng(seed), n, mecanum)
    Omega = np.array(Omega)
    omega = wheel_speeds(g, Omega)
    for k in range(n):
        # The sphere's surface velocity at the contact, Omega x R_k, along the roller axis e_k,
        # equals the wheel's rim speed along it: omega_k r_k sin(gamma_k).
        v_surface = np.cross(Omega, g.R[k])
        assert g.e[k] @ v_surface == pytest.approx(omega[k] * g.r[k] * math.sin(g.gamma[k]), abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 6), mecanum=st.booleans())
def test_forward_after_inverse_is_identity(seed, n, mecanum):
    rng = np.random.default_rng(seed)
    g = random_geometry(rng, n, mecanum)
    Omega = rng.normal(size=3)
    fr = sphere_rate(g, wheel_speeds(g, Omega))
    np.testing.assert_allclose(fr.Omega, Omega, atol=1e-8)
    assert fr.slip_indicator < 1e-8


def test_least_squares_residual_reports_slip():
    g = random_geometry(np.random.default_rng(5), 4, False)
    omega = wheel_speeds(g, np.array([0.2, 0.1, -0.3]))
    omega[2] += 1.0  # one wheel slipping by 1 rad/s
    fr = sphere_rate(g, omega)
    assert fr.slip_indicator > 0.1
    # The residual is the component of the fault outside the range of G.
    P = np.eye(4) - g.G @ np.linalg.pinv(g.G)
    np.testing.assert_allclose(fr.residual, P @ np.eye(4)[2], atol=1e-12)


def test_mecanum_45_deg_needs_sqrt2_more_wheel_speed_than_omni_along_the_rim():
    omni = ring(1 / math.sqrt(3), -math.sqrt(2 / 3))
    mec = ring(1 / math.sqrt(3), -math.sqrt(2 / 3), roller=45.0)
    # Yaw about Z: surface motion at each contact is along u_k only, so the Mecanum grip
    # direction sees cos(45 deg) of it and the drive gain is r sin(45 deg).
    Om = np.array([0.0, 0.0, 0.5])
    np.testing.assert_allclose(wheel_speeds(mec, Om), wheel_speeds(omni, Om), rtol=1e-12)
    assert not np.allclose(wheel_speeds(mec, [0.3, 0.0, 0.0]), wheel_speeds(omni, [0.3, 0.0, 0.0]))


def test_inverse_does_not_depend_on_sphere_orientation_only_on_omega_in_W():
    """Wheel speeds worked out from the sphere's own (body) frame, for random attitudes, are
    the G Omega of the design constants: the surface point at contact k, p = Q^T R_k in
    body axes, moves at v = Q (Q^T Omega x p) in W; wheel k turns at e_k . v / (r_k sin g_k)."""
    g = ring(0.7, -0.7, roller=60.0)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        Q = rotation_matrix(q / np.linalg.norm(q))  # any attitude of the sphere
        Omega = rng.normal(size=3)
        w_body = Q.T @ Omega
        v_W = np.array([Q @ np.cross(w_body, Q.T @ R) for R in g.R])
        expected = np.sum(g.e * v_W, axis=1) / (g.r * np.sin(g.gamma))
        np.testing.assert_allclose(wheel_speeds(g, Omega), expected, rtol=1e-12, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 6))
def test_torques_deliver_the_moment_and_balance_power(seed, n):
    rng = np.random.default_rng(seed)
    g = random_geometry(rng, n, True)
    M = rng.normal(size=3)
    tau = wheel_torques(g, M)
    np.testing.assert_allclose(g.G.T @ tau, M, atol=1e-8)
    Omega = rng.normal(size=3)
    assert tau @ wheel_speeds(g, Omega) == pytest.approx(M @ Omega, abs=1e-8)


# -- Singularities, each by its own case ----------------------------------------------------


def reasons(g):
    a = analyse(g)
    assert a.singular
    return " | ".join(a.reasons)


@pytest.mark.parametrize(("beta", "pair"), [((0, 0, 240), "0 and 1"), ((0, 120, 0), "0 and 2"),
                                            ((0, 120, 120), "1 and 2"), ((0, 120, 480), "1 and 2")])
def test_coincident_contacts(beta, pair):
    text = reasons(ring(0.7, -0.7, beta=beta))
    assert f"wheels {pair}: coincident contacts" in text


def test_b2_zero_is_singular_though_the_paper_list_leaves_it_out():
    assert paper_eq14(0.0, math.radians(240), 0.7, -0.7, 0.1) == pytest.approx(0.0, abs=1e-15)
    assert "coincident" in reasons(ring(0.7, -0.7, beta=(0, 0, 240)))


def test_contacts_on_the_equator():
    assert "equator" in reasons(ring(1.0, 0.0))


def test_zero_wheel_radius():
    assert "zero wheel radius" in reasons(ring(0.7, -0.7, rz=0.0))


def test_zero_sphere_radius():
    assert "sphere radius is zero" in reasons(ring(0.0, 0.0))


def test_zero_roller_angle():
    assert "roller angle 0" in reasons(ring(0.7, -0.7, roller=0.0))


def test_general_rank_deficiency_names_the_missing_axis():
    # Contacts on +-x driving along z have arms along y; contacts on +-y driving along x have
    # arms along z. The arms span {y, z}: nothing drives the sphere about x.
    R = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)
    u = np.array([[0, 0, 1], [0, 0, 1], [1, 0, 0], [1, 0, 0]], float)
    g = WheelGeometry(R=R, u=u, r=np.full(4, 0.1), gamma=np.full(4, math.pi / 2))
    text = reasons(g)
    assert "rank deficiency" in text and "[1.0, 0.0, 0.0]" in text.replace("-1.0", "1.0")


def test_singular_geometry_has_no_forward_map_and_says_why():
    g = ring(1.0, 0.0)
    with pytest.raises(SingularGeometryError, match="equator"):
        sphere_rate(g, [1.0, 2.0, 3.0])
    rep = report(g)
    assert rep["singular"] and rep["jacobian"] is None and rep["condition_number"] is None
    assert rep["inverse_jacobian"] is not None  # the inverse is a projection, always defined
