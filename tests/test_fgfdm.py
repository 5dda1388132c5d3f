"""The FGNetFDM v24 decoder and its conversion, against independent numbers (pure core)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from atlas_cueing import fgfdm
from atlas_cueing.frames import G0, qrotate


def packet(phi=0.0, theta=0.0, psi=0.0, phidot=0.0, thetadot=0.0, psidot=0.0, ax=0.0, ay=0.0, az=-32.174,
           version=24, cur_time=1234567890, warp=0) -> bytes:
    """A packet written field by field at the offsets of FlightGear's net_fdm.hxx (v24),
    independently of the decoder's struct."""
    b = bytearray(408)
    struct.pack_into(">II", b, 0, version, 0)
    struct.pack_into(">3d", b, 8, 0.1, 0.2, 300.0)  # lon, lat [rad], alt [m]
    struct.pack_into(">f", b, 32, 299.0)  # agl
    struct.pack_into(">3f", b, 36, phi, theta, psi)  # after agl
    struct.pack_into(">3f", b, 56, phidot, thetadot, psidot)  # after alpha, beta
    struct.pack_into(">3f", b, 100, ax, ay, az)  # after vcas .. v_body_w (11 floats from 56)
    struct.pack_into(">Ii", b, 356, cur_time, warp)  # after engines (164), tanks (20), wheels (52)
    return bytes(b)


def test_layout_is_408_bytes_and_fields_sit_where_flightgear_puts_them():
    assert fgfdm.FGNETFDM_SIZE == 408
    p = fgfdm.decode(packet(phi=0.25, theta=-0.125, psi=3.0, phidot=0.5, thetadot=-0.25, psidot=0.0625,
                            ax=1.5, ay=-2.5, az=-30.0, cur_time=1700000000, warp=-3600))
    assert (p.version, p.longitude, p.latitude, p.altitude) == (24, 0.1, 0.2, 300.0)
    assert (p.phi, p.theta, p.psi) == (0.25, -0.125, 3.0)  # exact in float32
    assert (p.phidot, p.thetadot, p.psidot) == (0.5, -0.25, 0.0625)
    assert (p.A_X_pilot, p.A_Y_pilot, p.A_Z_pilot) == (1.5, -2.5, -30.0)
    assert (p.cur_time, p.warp) == (1700000000, -3600)
    assert fgfdm.decode(fgfdm.encode(p)) == p


def test_level_flight_reads_one_g_down_in_m_s2():
    st = fgfdm.to_state(fgfdm.decode(packet(az=-32.174049)))  # 1 g in ft/s^2
    assert st.f_B[2] == pytest.approx(-G0, abs=1e-5)
    assert st.f_B[:2] == (0.0, 0.0)
    assert st.w_B == (0.0, 0.0, 0.0)
    assert abs(st.q_NB[0]) == pytest.approx(1.0, abs=1e-12)  # the identity (q and -q are one attitude)


def test_euler_rates_are_body_rates_only_when_level():
    assert fgfdm.body_rates(0.0, 0.0, 0.1, 0.2, 0.3) == pytest.approx((0.1, 0.2, 0.3))
    # banked 90 deg right: a heading rate shows on the pitch axis, a pitch-angle rate on -r
    assert fgfdm.body_rates(math.pi / 2, 0.0, 0.0, 0.2, 0.3) == pytest.approx((0.0, 0.3, -0.2), abs=1e-15)
    # a 30 deg bank turning at 0.16 rad/s, level: q = psidot sin 30, r = psidot cos 30
    assert fgfdm.body_rates(math.radians(30), 0.0, 0.0, 0.0, 0.16) == pytest.approx((0.0, 0.08, 0.16 * 0.75 ** 0.5))
    # pitched up 90 deg (the singular attitude of the Euler rates): psidot shows as -p
    assert fgfdm.body_rates(0.0, math.pi / 2, 0.0, 0.0, 0.3) == pytest.approx((-0.3, 0.0, 0.0), abs=1e-15)


@pytest.mark.parametrize("seed", range(20))
def test_body_rates_equal_the_rotation_matrix_derivative(seed):
    """Independent: w_B from R_NB(t) by central differences, R^T dR/dt = [w_B]x."""
    rng = np.random.default_rng(seed)
    e = rng.uniform([-math.pi, -1.4, -math.pi], [math.pi, 1.4, math.pi])
    de = rng.uniform(-2.0, 2.0, 3)
    h = 1e-6

    def R(t):
        phi, th, psi = e + de * t
        return Rotation.from_euler("ZYX", [psi, th, phi]).as_matrix()

    dR = (R(h) - R(-h)) / (2 * h)
    W = R(0).T @ dR
    w_ref = np.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(fgfdm.body_rates(*e[:2], *de), w_ref, atol=1e-8)


def test_attitude_quaternion_is_the_z_y_x_rotation():
    # heading 90 deg east: body x points east (N-E-D y); pitch 30 deg up: x climbs (-z)
    st = fgfdm.to_state(fgfdm.decode(packet(theta=math.radians(30), psi=math.radians(90))))
    x_N = qrotate(np.array(st.q_NB), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(x_N, [0.0, math.cos(math.radians(30)), -0.5], atol=1e-7)
    # a right bank of 45 deg: body y points down-right
    st = fgfdm.to_state(fgfdm.decode(packet(phi=math.radians(45))))
    y_N = qrotate(np.array(st.q_NB), np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(y_N, [0.0, 0.5 ** 0.5, 0.5 ** 0.5], atol=1e-7)
    assert math.isclose(sum(x * x for x in st.q_NB), 1.0, rel_tol=1e-12)


@pytest.mark.parametrize("buf,kind", [
    (b"", "short"),
    (b"\x00\x00", "short"),
    (packet()[:100], "short"),
    (packet()[:407], "short"),
    (packet() + b"\x00", "size"),
    (packet(version=25), "version"),
    (packet(version=0x18000000), "version"),  # 24, byte-swapped
    (packet(phi=float("nan")), "malformed"),
    (packet(psidot=float("inf")), "malformed"),
    (packet(az=1e9), "malformed"),
])
def test_other_versions_short_and_malformed_datagrams_are_refused(buf, kind):
    with pytest.raises(fgfdm.FDMDecodeError) as ei:
        fgfdm.decode(buf)
    assert ei.value.kind == kind


def test_byte_swapped_sender_is_named():
    with pytest.raises(fgfdm.FDMDecodeError, match="byte-swapped"):
        fgfdm.decode(packet(version=0x18000000))
