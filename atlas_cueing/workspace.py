"""Gantry workspace management: the command never leaves the position, velocity,
acceleration and jerk limits of an axis, and reaching a limit is a smooth braking
manoeuvre, never a clip of position that leaves velocity behind.

Per axis, each tick (dt [s]), given the washout's desired position p_d [m], velocity v_d
[m/s] and acceleration a_d [m/s^2]:

1. track:   a_ref = a_d + k_p (p_d - p) + k_v (v_d - v)
2. brake:   the speed from which the axis can still stop before the end of its stroke,
            decelerating at A_b = A/2 after a jerk ramp of t_j = 2 A / J:
                v_b(d) = A_b (sqrt(t_j^2 + 2 d / A_b) - t_j),  d = distance left [m]
            and the acceleration that reaches a speed bound v* with jerk J/2 and does not
            step past it within the tick:
                a <= min(sgn(v* - v) sqrt(J |v* - v|), (v* - v) / dt)
3. limit:   a within the braking band, within +-J dt of the previous a, within +-A.
4. integrate exactly for constant a: p += v dt + a dt^2 / 2;  v += a dt.

Half the deceleration and half the jerk are kept in reserve for the jerk-limited transition onto the braking
curve; tests drive the limiter with random aggressive demands and check every limit.
"""

from __future__ import annotations

import math

from .jit import compiled, flush


@compiled
def brake_speed(d: float, A: float, J: float) -> float:
    """Largest speed [m/s] that can still stop within distance d [m] (0 if d <= 0)."""
    if d <= 0.0:
        return 0.0
    Ab = 0.5 * A
    tj = 2.0 * A / J
    # d = v tj + v^2 / (2 Ab)  solved for v >= 0
    return Ab * (math.sqrt(tj * tj + 2.0 * d / Ab) - tj)


@compiled
def _speed_bound(d: float, V: float, A: float, J: float) -> float:
    """min(V, brake_speed(d)), without the square root when the stroke left is ample:
    brake_speed(d) >= V exactly when d >= V t_j + V^2 / (2 A_b)."""
    if d >= V * (2.0 * A / J) + V * V / A:
        return V
    return min(V, brake_speed(d, A, J))


@compiled
def _accel_bound(dv: float, A: float, J: float) -> float:
    """min(A, sgn(dv) sqrt(J |dv|)): the acceleration from which a speed margin dv can be
    closed with jerk J/2 (half kept in reserve, as for the braking curve: following the
    curve tick by tick then never needs the full jerk limit). The root is skipped when it
    exceeds A: dv >= A^2 / J."""
    if dv >= A * A / J:
        return A
    return math.sqrt(J * dv) if dv >= 0.0 else -math.sqrt(-J * dv)


@compiled
def bounded_step(p: float, v: float, a_prev: float, a_ref: float, P: float, V: float, A: float, J: float,
                 dt: float) -> tuple[float, float, float, int]:
    """Steps 2-4: bound a_ref by the braking band, the jerk and the acceleration limits,
    then integrate one tick. Returns (p, v, a, clamped)."""
    # 2. speed bounds from the stroke left on each side, and from the velocity limit
    v_hi = _speed_bound(P - p - abs(v) * dt, V, A, J)
    v_lo = -_speed_bound(P + p - abs(v) * dt, V, A, J)
    a_hi = min(_accel_bound(v_hi - v, A, J), (v_hi - v) / dt)
    a_lo = max(-_accel_bound(v - v_lo, A, J), (v_lo - v) / dt)
    # 3. the braking band first, then the jerk limit, then the acceleration limit
    a = a_ref
    if a > a_hi:
        a = a_hi
    if a < a_lo:
        a = a_lo
    jd = J * dt
    if a > a_prev + jd:
        a = a_prev + jd
    if a < a_prev - jd:
        a = a_prev - jd
    if a > A:
        a = A
    if a < -A:
        a = -A
    # 4. integrate exactly for a constant acceleration over the tick
    p_new = p + v * dt + 0.5 * a * dt * dt
    v_new = v + a * dt
    clamped = 0
    if p_new > P:
        p_new, v_new, clamped = P, 0.0, 1
    elif p_new < -P:
        p_new, v_new, clamped = -P, 0.0, 1
    return flush(p_new), flush(v_new), flush(a), clamped


@compiled
def limit_axis(
    p: float, v: float, a_prev: float,
    p_d: float, v_d: float, a_d: float,
    P: float, V: float, A: float, J: float,
    kp: float, kv: float, dt: float,
) -> tuple[float, float, float, int]:
    """One tick of one axis tracking the washout's desired motion. Returns (p, v, a,
    clamped); clamped = 1 only if the last-resort position clamp acted (it never should:
    tests assert it)."""
    # 1. track the washout's desired motion
    a_ref = a_d + kp * (p_d - p) + kv * (v_d - v)
    return bounded_step(p, v, a_prev, a_ref, P, V, A, J, dt)


@compiled
def follow_axis(
    p: float, v: float, a_prev: float,
    p_c: float, v_c: float, a_c: float,
    P: float, V: float, A: float, J: float,
    kp: float, kv: float, dt: float,
) -> tuple[float, float, float, int]:
    """The drive-side check of a commanded state (p_c, v_c, a_c) one tick ahead.

    The reference compares the command with where the axis would be after the tick under
    the command's own acceleration, p + v dt + a_c dt^2 / 2 and v + a_c dt: a command
    that is reachable within the limits passes through exactly (a = a_c); one that is not
    (a restart, a bad message) is tracked smoothly, within the limits.
    """
    a_ref = a_c + kp * (p_c - (p + v * dt + 0.5 * a_c * dt * dt)) + kv * (v_c - (v + a_c * dt))
    return bounded_step(p, v, a_prev, a_ref, P, V, A, J, dt)
