"""FlightGear's native FDM packet (FGNetFDM, version 24) and its exact conversion to a
vehicle state.

What FlightGear sends with ``--native-fdm=socket,out,60,127.0.0.1,5500,udp`` and what
standalone JSBSim sends with ``<output type="FLIGHTGEAR" protocol="UDP" .../>``: one UDP
datagram of 408 bytes per frame, network byte order (big-endian), fields as in
FlightGear's ``net_fdm.hxx``. Only what motion cueing needs is converted (docs/flightgear.md):

* attitude: ``phi, theta, psi`` [rad], aerospace Z-Y-X Euler angles -> q_NB (scalar first);
* body rates: ``phidot, thetadot, psidot`` are **Euler-angle rates** [rad/s], not body
  rates; the body rates are
  p = phidot - psidot sin(theta),
  q = thetadot cos(phi) + psidot sin(phi) cos(theta),
  r = -thetadot sin(phi) + psidot cos(phi) cos(theta);
* specific force: ``A_X_pilot, A_Y_pilot, A_Z_pilot`` are the specific force at the pilot
  in body axes [ft/s^2] (level flight: about -32.2 on z) -> times 0.3048 m/ft.

The packet carries floats (float32) for all of these: the conversion is exact, the input
is float32-precise. Pure: no sockets here (the source stage owns the UDP side).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from .frames import quaternion_from_euler

FGNETFDM_VERSION = 24
#: version, padding | lon, lat, alt | 22 floats (agl .. slip_deg) | engines | tanks | wheels
#: | cur_time, warp, visibility | 10 control surface floats
FGNETFDM = struct.Struct(">II3d22fI4I36fI4fI3I9fIif10f")
FGNETFDM_SIZE = FGNETFDM.size  # 408
FT = 0.3048  # m per ft

#: Field names of the 22 floats after lon, lat, alt, in packet order.
FLOATS = ("agl", "phi", "theta", "psi", "alpha", "beta", "phidot", "thetadot", "psidot", "vcas", "climb_rate",
          "v_north", "v_east", "v_down", "v_body_u", "v_body_v", "v_body_w", "A_X_pilot", "A_Y_pilot", "A_Z_pilot",
          "stall_warning", "slip_deg")

#: Plausibility: beyond these a value is an encoding error (or a crashed sim), not a vehicle.
MAX_SPECIFIC_FORCE_FT_S2 = 30.0 * 32.174
MAX_RATE_RAD_S = 50.0
MAX_ANGLE_RAD = 1.0e4


class FDMDecodeError(ValueError):
    """A datagram that is not a usable FGNetFDM v24 packet; ``kind`` says why
    (``short``, ``version``, ``size``, ``malformed``)."""

    def __init__(self, kind: str, text: str) -> None:
        super().__init__(text)
        self.kind = kind


@dataclass(frozen=True)
class FGNetFDM:
    """The fields of one packet that the bridge uses (angles [rad], rates [rad/s],
    specific force [ft/s^2], as sent)."""

    version: int
    longitude: float
    latitude: float
    altitude: float
    phi: float
    theta: float
    psi: float
    phidot: float
    thetadot: float
    psidot: float
    A_X_pilot: float
    A_Y_pilot: float
    A_Z_pilot: float
    cur_time: int
    warp: int


_I_PHI = 5 + FLOATS.index("phi")
_I_EULER_RATES = 5 + FLOATS.index("phidot")
_I_ACCEL = 5 + FLOATS.index("A_X_pilot")
# cur_time and warp: 14th and 13th field from the end (then visibility and 10 surfaces)
_I_CUR_TIME = -13
_N_FIELDS = len(FGNETFDM.unpack(bytes(FGNETFDM_SIZE)))


def decode(buf: bytes) -> FGNetFDM:
    """One datagram -> :class:`FGNetFDM`; :class:`FDMDecodeError` for anything else."""
    if len(buf) < 4:
        raise FDMDecodeError("short", f"datagram of {len(buf)} bytes: too short for an FGNetFDM version")
    version = struct.unpack_from(">I", buf, 0)[0]
    if version != FGNETFDM_VERSION:
        swapped = struct.unpack_from("<I", buf, 0)[0]
        hint = " (byte-swapped: the sender is not in network byte order)" if swapped == FGNETFDM_VERSION else ""
        raise FDMDecodeError("version", f"FGNetFDM version {version}{hint}; this bridge reads version "
                             f"{FGNETFDM_VERSION}")
    if len(buf) != FGNETFDM_SIZE:
        kind = "short" if len(buf) < FGNETFDM_SIZE else "size"
        raise FDMDecodeError(kind, f"FGNetFDM v{FGNETFDM_VERSION} is {FGNETFDM_SIZE} bytes, got {len(buf)}")
    v = FGNETFDM.unpack(buf)
    att = v[_I_PHI:_I_PHI + 3]
    rates = v[_I_EULER_RATES:_I_EULER_RATES + 3]
    acc = v[_I_ACCEL:_I_ACCEL + 3]
    for name, vals, limit in (("attitude", att, MAX_ANGLE_RAD), ("Euler rates", rates, MAX_RATE_RAD_S),
                              ("A_pilot", acc, MAX_SPECIFIC_FORCE_FT_S2)):
        for x in vals:
            if not math.isfinite(x) or abs(x) > limit:
                raise FDMDecodeError("malformed", f"FGNetFDM {name}: {x!r} is not a finite value within {limit:g}")
    return FGNetFDM(version=version, longitude=v[2], latitude=v[3], altitude=v[4], phi=att[0], theta=att[1],
                    psi=att[2], phidot=rates[0], thetadot=rates[1], psidot=rates[2], A_X_pilot=acc[0],
                    A_Y_pilot=acc[1], A_Z_pilot=acc[2], cur_time=v[_I_CUR_TIME], warp=v[_I_CUR_TIME + 1])


def encode(p: FGNetFDM) -> bytes:
    """A packet with these fields and zeros elsewhere (for tests and simulators in Python)."""
    vals: list = [0] * _N_FIELDS
    vals[0] = p.version
    vals[2:5] = [p.longitude, p.latitude, p.altitude]
    vals[_I_PHI:_I_PHI + 3] = [p.phi, p.theta, p.psi]
    vals[_I_EULER_RATES:_I_EULER_RATES + 3] = [p.phidot, p.thetadot, p.psidot]
    vals[_I_ACCEL:_I_ACCEL + 3] = [p.A_X_pilot, p.A_Y_pilot, p.A_Z_pilot]
    vals[_I_CUR_TIME] = p.cur_time
    vals[_I_CUR_TIME + 1] = p.warp
    return FGNETFDM.pack(*vals)


def body_rates(phi: float, theta: float, phidot: float, thetadot: float, psidot: float) -> tuple[float, float, float]:
    """Body rates p, q, r [rad/s] from Z-Y-X Euler angles and their rates (exact)."""
    sphi, cphi = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(theta), math.cos(theta)
    return (phidot - psidot * sth,
            thetadot * cphi + psidot * sphi * cth,
            -thetadot * sphi + psidot * cphi * cth)


@dataclass(frozen=True)
class FDMState:
    """A packet in the project's conventions: f_B [m/s^2], w_B [rad/s], q_NB scalar first."""

    f_B: tuple[float, float, float]
    w_B: tuple[float, float, float]
    q_NB: tuple[float, float, float, float]


def to_state(p: FGNetFDM) -> FDMState:
    """The exact conversion of a packet (module docstring)."""
    q = quaternion_from_euler(np.array(p.phi), np.array(p.theta), np.array(p.psi))
    return FDMState(f_B=(p.A_X_pilot * FT, p.A_Y_pilot * FT, p.A_Z_pilot * FT),
                    w_B=body_rates(p.phi, p.theta, p.phidot, p.thetadot, p.psidot),
                    q_NB=tuple(float(x) for x in q))  # type: ignore[arg-type]
