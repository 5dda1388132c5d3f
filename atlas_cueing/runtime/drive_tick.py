"""One drive tick, compiled: the arithmetic of :class:`~.drive_controller.DriveController`.

The controller decides *what* to follow (a command, a ride-through setpoint, rest); this
module moves the drives one period towards it within the limits in force. It was Python on
3-vectors (about 300 us a tick on the reference 2-core machine, most of a core at 1 kHz
with the zenoh I/O); compiled it is a few microseconds and allocates nothing.

Frames and units: gantry p [m], v [m/s], a [m/s^2] per axis of W; q_WC scalar first;
sphere Omega [rad/s], Omega_dot [rad/s^2] as vectors in W; wheel speeds omega = G Omega.

The commanded setpoint ``c`` is one row of 15: p, v, a, Omega, Omega_dot (the layout of a
ride-through plan row after its time). The sphere's limits are rows of 5 in the order
:data:`SPHERE_LIMITS`: the config's in ``s_lim``, the ones in force in ``s_eff``.
"""

from __future__ import annotations

import math

import numpy as np

from ..frames import qexp, qmul, qnormalize
from ..jit import compiled
from ..workspace import follow_axis

#: Order of the sphere's limits in ``s_lim`` / ``s_eff``: speed |Omega| [rad/s],
#: acceleration |Omega_dot| [rad/s^2], jerk [rad/s^3], wheel speed [rad/s], wheel
#: acceleration [rad/s^2].
SPHERE_LIMITS = ("rate", "accel", "jerk", "wheel_speed", "wheel_accel")
RATE, ACCEL, JERK, WHEEL_SPEED, WHEEL_ACCEL = range(5)

#: Components of a setpoint row ``c``.
C_P, C_V, C_A, C_OM, C_OMD = 0, 3, 6, 9, 12
SETPOINT_SIZE = 15


@compiled
def stop_distance(v_out: float, a_out: float, A: float, J: float) -> float:
    """How far an axis moving outward at v_out [m/s] with acceleration a_out [m/s^2] still
    goes before it stops, on the braking curve of ``workspace.bounded_step`` (deceleration
    A/2 after a jerk ramp of 2 A / J; a_out first brought to zero at J/2)."""
    ta = 2.0 * max(a_out, 0.0) / J
    v = max(v_out, 0.0) + max(a_out, 0.0) * ta
    tj = 2.0 * A / J
    return v * ta + v * tj + v * v / A


@compiled
def stop_at(p: float, v: float, a: float, A: float, J: float, dt: float) -> float:
    """|Where an axis at p [m] moving at v [m/s] stops| on that braking curve, towards the
    end it moves to, with a margin of two ticks."""
    way = 1.0 if v >= 0 else -1.0
    return abs(p + way * (stop_distance(abs(v), a * way, A, J) + 2.0 * abs(v) * dt))


@compiled
def _norm3(x0: float, x1: float, x2: float) -> float:
    return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


@compiled
def _max_wheel(G: np.ndarray, x0: float, x1: float, x2: float) -> float:
    """max_i |(G x)_i|: the fastest wheel for the sphere vector x."""
    m = 0.0
    for i in range(G.shape[0]):
        w = abs(G[i, 0] * x0 + G[i, 1] * x1 + G[i, 2] * x2)
        if w > m:
            m = w
    return m


@compiled
def ease_into_limits(p, v, a, Om, Omd, P, V, A, J, P_eff, V_eff, A_eff, J_eff, s_lim, s_eff, G, dt) -> None:
    """Move the limits in force (``*_eff``, in place) towards the config's as far as the
    motion allows (the policy is :meth:`DriveController._ease_into_limits`'s docstring)."""
    for i in range(3):
        inside = (abs(p[i]) <= P[i] and abs(v[i]) <= V[i] and abs(a[i]) <= A[i]
                  and stop_at(p[i], v[i], a[i], A[i], J[i], dt) <= 0.9 * P[i])
        if inside:
            A_eff[i], J_eff[i] = A[i], J[i]
        else:
            A_eff[i], J_eff[i] = max(A[i], A_eff[i]), max(J[i], J_eff[i])
        V_eff[i] = max(V[i], min(V_eff[i] - 0.5 * A_eff[i] * dt, max(abs(v[i]), V[i])))
        reach = max(abs(p[i]), stop_at(p[i], v[i], a[i], A_eff[i], J_eff[i], dt))
        P_eff[i] = max(P[i], min(P_eff[i], reach))
    om, al = _norm3(Om[0], Om[1], Om[2]), _norm3(Omd[0], Omd[1], Omd[2])
    ws, wa = _max_wheel(G, Om[0], Om[1], Om[2]), _max_wheel(G, Omd[0], Omd[1], Omd[2])
    inside = om <= s_lim[RATE] and al <= s_lim[ACCEL] and ws <= s_lim[WHEEL_SPEED] and wa <= s_lim[WHEEL_ACCEL]
    if inside:
        s_eff[ACCEL], s_eff[JERK], s_eff[WHEEL_ACCEL] = s_lim[ACCEL], s_lim[JERK], s_lim[WHEEL_ACCEL]
    else:
        s_eff[ACCEL] = max(s_lim[ACCEL], s_eff[ACCEL])
        s_eff[JERK] = max(s_lim[JERK], s_eff[JERK])
        s_eff[WHEEL_ACCEL] = max(s_lim[WHEEL_ACCEL], s_eff[WHEEL_ACCEL])
    # ... but never below where the sphere's speed still goes while its outward
    # acceleration a is taken to zero within the jerk limit (a^2 / J on the braking curve of
    # sphere_step, and a tick): a limit met while accelerating is no step
    floor, floor_w = 0.0, 0.0
    if om > 1e-12:
        r0, r1, r2 = Om[0] / om, Om[1] / om, Om[2] / om
        a_out = Omd[0] * r0 + Omd[1] * r1 + Omd[2] * r2
        if a_out > 0.0:
            floor = om + a_out * a_out / s_eff[JERK] + 2.0 * a_out * dt
            floor_w = _max_wheel(G, r0, r1, r2) * floor
    s_eff[RATE] = max(s_lim[RATE], min(s_eff[RATE] - 0.5 * s_eff[ACCEL] * dt, max(om, s_lim[RATE])),
                      min(floor, s_eff[RATE]))
    s_eff[WHEEL_SPEED] = max(s_lim[WHEEL_SPEED],
                             min(s_eff[WHEEL_SPEED] - 0.5 * s_eff[WHEEL_ACCEL] * dt, max(ws, s_lim[WHEEL_SPEED])),
                             min(floor_w, s_eff[WHEEL_SPEED]))


@compiled
def gantry_step(p, v, a, c, P, P_eff, V_eff, A_eff, J_eff, kp, kv, dt) -> tuple[bool, int]:
    """One tick of the gantry (p, v, a in place) towards the commanded (p, v, a) in ``c``,
    each axis through ``workspace.follow_axis`` within the limits in force, the commanded
    position first clipped to the config's stroke P. Returns (limited: the command was not
    followed exactly, position clamps: the last-resort clamp acted)."""
    limited = False
    clamps = 0
    for i in range(3):
        pc_in, a_c = c[C_P + i], c[C_A + i]
        pc = min(max(pc_in, -P[i]), P[i])
        p_i, v_i, a_i, clamped = follow_axis(p[i], v[i], a[i], pc, c[C_V + i], a_c, P_eff[i], V_eff[i],
                                             A_eff[i], J_eff[i], kp, kv, dt)
        clamps += clamped
        if abs(a_i - a_c) > 1e-9 * max(1.0, abs(a_c)) or pc != pc_in:
            limited = True
        p[i], v[i], a[i] = p_i, v_i, a_i
    return limited, clamps


@compiled
def sphere_step(q, Om, Omd, c, s_eff, G, dt) -> tuple[bool, bool]:
    """One tick of the sphere (q, Omega, Omega_dot in place) towards the commanded Omega
    (with its Omega_dot) in ``c``, within the limits in force ``s_eff``.

    alpha_ref = Omd_c + e / dt, e = Om_c - (Omega + Omd_c dt) the error left after the
    command's own acceleration, its closing part no faster than sqrt(J |e|) (no overshoot at
    half the jerk limit); then jerk, acceleration and wheel-acceleration limits on the
    change (the direction of a change kept: wheels are never limited one by one), and a
    speed bound approached on a braking curve. q_WC <- exp(Omega dt) q_WC.

    Returns (limited: the command's Omega_dot was not followed exactly, clamped: the
    last-resort speed clamp acted).
    """
    Vs, As, Js, Ws, Aw = s_eff[RATE], s_eff[ACCEL], s_eff[JERK], s_eff[WHEEL_SPEED], s_eff[WHEEL_ACCEL]
    limited = False
    alpha = np.empty(3)
    e = np.empty(3)
    for i in range(3):
        e[i] = c[C_OM + i] - (Om[i] + c[C_OMD + i] * dt)
    en = _norm3(e[0], e[1], e[2])
    # the closing part no faster than sqrt(J |e|)
    k_close = 1.0
    close = math.sqrt(Js * en)
    if en / dt > close:
        k_close = close / (en / dt)
        limited = True
    for i in range(3):
        alpha[i] = c[C_OMD + i] + (e[i] / dt) * k_close
    # speed: the bound along the present direction of motion (the sphere's own, and the
    # speed at which the first wheel saturates), approached on a braking curve
    om = _norm3(Om[0], Om[1], Om[2])
    if om > 1e-12:
        r0, r1, r2 = Om[0] / om, Om[1] / om, Om[2] / om
        v_dir = min(Vs, Ws / max(_max_wheel(G, r0, r1, r2), 1e-12))
        margin = v_dir - om
        a_out = alpha[0] * r0 + alpha[1] * r1 + alpha[2] * r2
        a_max = min(math.sqrt(Js * margin) if margin > 0 else -math.sqrt(-Js * margin), margin / dt)
        if a_out > a_max:
            alpha[0] += (a_max - a_out) * r0
            alpha[1] += (a_max - a_out) * r1
            alpha[2] += (a_max - a_out) * r2
            limited = True
    if not (math.isfinite(alpha[0]) and math.isfinite(alpha[1]) and math.isfinite(alpha[2])):
        for i in range(3):  # cannot happen for a command within MAX_MAGNITUDE
            alpha[i] = -Omd[i]
        limited = True
    # jerk on the change of acceleration, then the acceleration limits
    lj = la = False
    d0, d1, d2 = alpha[0] - Omd[0], alpha[1] - Omd[1], alpha[2] - Omd[2]
    dn = _norm3(d0, d1, d2)
    if dn > Js * dt:
        k = Js * dt / dn
        d0, d1, d2 = d0 * k, d1 * k, d2 * k
        lj = True
    alpha[0], alpha[1], alpha[2] = Omd[0] + d0, Omd[1] + d1, Omd[2] + d2
    an = _norm3(alpha[0], alpha[1], alpha[2])
    if an > As:
        for i in range(3):
            alpha[i] *= As / an
        la = True
    wa = _max_wheel(G, alpha[0], alpha[1], alpha[2])
    if wa > Aw:
        for i in range(3):
            alpha[i] *= Aw / wa
        la = True
    Om_new = np.empty(3)
    for i in range(3):
        Om_new[i] = Om[i] + alpha[i] * dt
    # last resort (the braking curve above keeps inside): never faster than the limit in
    # force, nor than now if above it (coming down is the braking curve's, not a step)
    om_new, ws = _norm3(Om_new[0], Om_new[1], Om_new[2]), _max_wheel(G, Om_new[0], Om_new[1], Om_new[2])
    om_cap = max(Vs, om)
    ws_cap = max(Ws, _max_wheel(G, Om[0], Om[1], Om[2]))
    scale = min(1.0, om_cap / max(om_new, 1e-300), ws_cap / max(ws, 1e-300))
    clamped = False
    if scale < 1.0:
        for i in range(3):
            Om_new[i] *= scale
            alpha[i] = (Om_new[i] - Om[i]) / dt
        clamped = True
        limited = True
    # exact to what was commanded?
    dev, ref = 0.0, 0.0
    for i in range(3):
        dev = max(dev, abs(alpha[i] - c[C_OMD + i]))
        ref = max(ref, abs(c[C_OMD + i]))
    for i in range(3):
        Omd[i] = alpha[i]
        Om[i] = Om_new[i]
    qn = qnormalize(qmul(qexp((Om[0] * dt, Om[1] * dt, Om[2] * dt)), (q[0], q[1], q[2], q[3])))
    for i in range(4):
        q[i] = qn[i]
    return limited or lj or la or dev > 1e-9 * max(1.0, ref), clamped


@compiled
def drive_tick(p, v, a, q, Om, Omd, c, P, V, A, J, P_eff, V_eff, A_eff, J_eff, s_lim, s_eff, G, kp, kv,
               dt) -> tuple[bool, bool, int, bool]:
    """One drive tick towards the setpoint ``c``: the limits in force eased towards the
    config's, then the gantry and the sphere stepped within them (all in place). Returns
    (gantry limited, sphere limited, gantry position clamps, sphere speed clamped)."""
    ease_into_limits(p, v, a, Om, Omd, P, V, A, J, P_eff, V_eff, A_eff, J_eff, s_lim, s_eff, G, dt)
    lim_g, clamps = gantry_step(p, v, a, c, P, P_eff, V_eff, A_eff, J_eff, kp, kv, dt)
    lim_s, clamped = sphere_step(q, Om, Omd, c, s_eff, G, dt)
    return lim_g, lim_s, clamps, clamped


def warm_up(lim) -> None:
    """One tick on scratch state with these limits (``DriveLimits``): every compiled entry
    point loaded or compiled now, not at the first command."""
    z = np.zeros
    q = np.array([1.0, 0.0, 0.0, 0.0])
    drive_tick(z(3), z(3), z(3), q, z(3), z(3), z(SETPOINT_SIZE), lim.P, lim.V, lim.A, lim.J, lim.P.copy(),
               lim.V.copy(), lim.A.copy(), lim.J.copy(), lim.s_lim, lim.s_lim.copy(), lim.G, lim.kp, lim.kv, lim.dt)
