"""Conditioning of irregular, low-rate vehicle input for the fixed-rate control loop.

Vehicle telemetry arrives at 60-120 Hz, with jitter and the odd dropped sample; the loop
runs at ``rates.control_hz``. Each of the six channels (f_B x, y, z [m/s^2] and w_B
p, q, r [rad/s]) is tracked by a Kalman filter with a constant-rate model (white
"jerk" process noise), state [x, x_dot]:

    F = [[1, dt], [0, 1]],   Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]],   H = [1, 0],  R = r.

Between samples the loop reads the filter's extrapolation x + x_dot h (h capped at
``max_extrapolation_s``, after which the value is held). When a sample arrives the
estimate moves; the difference to the old extrapolation at that instant is faded out
linearly over one input period, so the conditioned signal is continuous at the control
rate. The vehicle attitude q_NB is carried the same way: propagated with the body rates,
the jump at each sample faded out on SO(3).

The Kalman step is compiled (the equations of filterpy's ``KalmanFilter.predict`` and
Joseph-form ``update``, channel by channel), and the live and replay paths share it: a
filterpy step costs ~30 us a sample where a replay must run at > 10^6 ticks/s, and a live
run must be reproducible bit for bit by replaying its recording. Tests hold the compiled
step to filterpy's KalmanFilter.

A *segment* is what the control loop needs from the latest sample (layout ``SEG_*``).
"""

from __future__ import annotations

import numpy as np

from .config import ConditioningConfig
from .frames import qexp, qlog, qmul, qnormalize
from .jit import compiled, flush
from .layout import Field, Layout

N_CH = 6
#: The segment vector (one table, ``atlas_cueing.layout``; plain int constants for numba)
SEGMENT = Layout("conditioning segment", [
    Field("t", unit="s", doc="time of the sample"),
    Field("fade", unit="s", doc="fade-out time of the jump at the sample"),
    Field("x", N_CH, doc="filtered channels f_B, w_B"),
    Field("xd", N_CH, doc="their rates, for the extrapolation"),
    Field("off", N_CH, doc="jump of each channel at the sample, faded out"),
    Field("q", 4, doc="attitude of the sample, scalar first"),
    Field("qoff", 3, unit="rad", doc="attitude jump (rotation vector), faded out"),
    Field("hmax", unit="s", doc="longest extrapolation"),
])
SEG_T, SEG_FADE, SEG_X, SEG_XD, SEG_OFF, SEG_Q, SEG_QOFF, SEG_HMAX = SEGMENT.offsets(
    "t", "fade", "x", "xd", "off", "q", "qoff", "hmax")
SEG_LEN = SEGMENT.size
#: Initial variance of the rate states [(unit/s)^2].
P0_RATE = 100.0


def noise_vectors(cfg: ConditioningConfig) -> tuple[np.ndarray, np.ndarray]:
    q = np.array([cfg.process_noise_force] * 3 + [cfg.process_noise_rate] * 3)
    r = np.array([cfg.measurement_noise_force] * 3 + [cfg.measurement_noise_rate] * 3)
    return q, r


@compiled
def sample_segment(seg: np.ndarray, tau: float, u: np.ndarray, with_attitude: bool) -> None:
    """Conditioned input at time tau [s] into u: f_B (3), w_B (3), q_NB (4).

    The attitude is propagated only ``with_attitude`` (the modes that use it).
    """
    h = tau - seg[SEG_T]
    if h < 0.0:
        h = 0.0
    fade = 1.0 - h / seg[SEG_FADE]
    if fade < 0.0:
        fade = 0.0
    hx = min(h, seg[SEG_HMAX])
    for i in range(N_CH):
        u[i] = seg[SEG_X + i] + seg[SEG_XD + i] * hx + seg[SEG_OFF + i] * fade
    if not with_attitude:
        u[6], u[7], u[8], u[9] = 1.0, 0.0, 0.0, 0.0
        return
    # q(tau) = exp(fade * off) (x) q_k (x) exp(w_k h)  (body rates propagate on the right)
    qk = (seg[SEG_Q], seg[SEG_Q + 1], seg[SEG_Q + 2], seg[SEG_Q + 3])
    wk = (seg[SEG_X + 3] * hx, seg[SEG_X + 4] * hx, seg[SEG_X + 5] * hx)
    off = (seg[SEG_QOFF] * fade, seg[SEG_QOFF + 1] * fade, seg[SEG_QOFF + 2] * fade)
    q = qnormalize(qmul(qexp(off), qmul(qk, qexp(wk))))
    for i in range(4):
        u[6 + i] = q[i]


@compiled
def next_segment(old: np.ndarray, first: bool, t: float, x: np.ndarray, xd: np.ndarray, q_meas: np.ndarray,
                 fade_s: float, hmax: float) -> np.ndarray:
    """The segment after a sample at t [s], continuous with the old one's extrapolation."""
    seg = np.zeros(SEG_LEN)
    seg[SEG_T] = t
    seg[SEG_FADE] = fade_s
    seg[SEG_HMAX] = hmax
    seg[SEG_X:SEG_X + N_CH] = x
    seg[SEG_XD:SEG_XD + N_CH] = xd
    seg[SEG_Q:SEG_Q + 4] = q_meas
    if not first:
        u = np.empty(10)
        sample_segment(old, t, u, True)
        for i in range(N_CH):
            seg[SEG_OFF + i] = flush(u[i] - x[i])
        # offset rotation, left-multiplied: q_old(t) = exp(off) q_new(t)
        qo = (u[6], u[7], u[8], u[9])
        off = qlog(qmul(qo, (q_meas[0], -q_meas[1], -q_meas[2], -q_meas[3])))
        for i in range(3):
            seg[SEG_QOFF + i] = flush(off[i])
    return seg


@compiled
def kf_step(x: np.ndarray, P: np.ndarray, dt: float, z: np.ndarray, q: np.ndarray, r: np.ndarray) -> None:
    """Predict by dt and update with z, six independent 2-state filters, in place.

    x: (6, 2) [value, rate]; P: (6, 2, 2). The same equations as filterpy's
    ``KalmanFilter.predict`` / ``update`` (Joseph form).
    """
    for c in range(x.shape[0]):
        # x = F x ;  P = F P F' + Q
        x0 = x[c, 0] + dt * x[c, 1]
        x1 = x[c, 1]
        p00, p01, p10, p11 = P[c, 0, 0], P[c, 0, 1], P[c, 1, 0], P[c, 1, 1]
        a00 = p00 + dt * (p10 + p01) + dt * dt * p11
        a01 = p01 + dt * p11
        a10 = p10 + dt * p11
        a11 = p11
        qc = q[c]
        a00 += qc * dt**3 / 3.0
        a01 += qc * dt**2 / 2.0
        a10 += qc * dt**2 / 2.0
        a11 += qc * dt
        # y = z - H x ;  S = H P H' + R ;  K = P H' / S
        y = z[c] - x0
        S = a00 + r[c]
        k0 = a00 / S
        k1 = a10 / S
        x[c, 0] = flush(x0 + k0 * y)
        x[c, 1] = flush(x1 + k1 * y)
        # P = (I - K H) P (I - K H)' + K R K'
        b00 = (1 - k0) * a00
        b01 = (1 - k0) * a01
        b10 = -k1 * a00 + a10
        b11 = -k1 * a01 + a11
        P[c, 0, 0] = b00 * (1 - k0) + k0 * r[c] * k0
        P[c, 0, 1] = -b00 * k1 + b01 + k0 * r[c] * k1
        P[c, 1, 0] = b10 * (1 - k0) + k1 * r[c] * k0
        P[c, 1, 1] = -b10 * k1 + b11 + k1 * r[c] * k1


class InputConditioner:
    """Streaming conditioner: feed samples with :meth:`update`, read :attr:`segment`.

    It runs the same compiled Kalman step as :func:`condition_all`, so a live run and a
    replay of its recording are bit-identical; filterpy's KalmanFilter is the reference
    the tests hold that step to.
    """

    def __init__(self, cfg: ConditioningConfig, control_dt: float) -> None:
        self.cfg = cfg
        self.control_dt = control_dt
        self.q, self.r = noise_vectors(cfg)
        self.x = np.zeros((N_CH, 2))
        self.P = np.zeros((N_CH, 2, 2))
        self.t_last: float | None = None
        self.fade = 0.0
        self.segment = np.zeros(SEG_LEN)
        self.samples = 0

    def retune(self, cfg: ConditioningConfig) -> None:
        """New noise settings from the next sample on; the estimate carries over."""
        self.cfg = cfg
        self.q, self.r = noise_vectors(cfg)

    def update(self, t: float, z: np.ndarray, q_nb: np.ndarray) -> None:
        """A vehicle sample at t [s]: z = [f_B (3), w_B (3)], q_NB (4, scalar first)."""
        z = np.asarray(z, dtype=float)
        first = self.t_last is None
        if self.t_last is None:
            init_filter(self.x, self.P, z, self.r)
            self.fade = initial_fade(self.control_dt)
        else:
            dt = t - self.t_last
            kf_step(self.x, self.P, dt, z, self.q, self.r)
            self.fade = next_fade(self.fade, dt, self.control_dt)
        self.t_last = t
        self.segment = next_segment(self.segment, first, t, self.x[:, 0].copy(), self.x[:, 1].copy(),
                                    np.asarray(q_nb, dtype=float), self.fade, self.cfg.max_extrapolation_s)
        self.samples += 1


@compiled
def init_filter(x: np.ndarray, P: np.ndarray, z: np.ndarray, r: np.ndarray) -> None:
    """First sample: value measured (variance R), rate unknown (variance P0_RATE)."""
    x[:, :] = 0.0
    P[:, :, :] = 0.0
    for c in range(N_CH):
        x[c, 0] = z[c]
        P[c, 0, 0] = r[c]
        P[c, 1, 1] = P0_RATE


@compiled
def initial_fade(control_dt: float) -> float:
    """Fade length before any input period is known: one 60 Hz frame [s]."""
    return min(max(1.0 / 60.0, control_dt), 0.1)


@compiled
def next_fade(fade: float, dt_in: float, control_dt: float) -> float:
    """Running estimate of the input period (the fade length) [s], in [control dt, 0.1 s]."""
    return min(max(0.9 * fade + 0.1 * dt_in, control_dt), 0.1)


@compiled
def condition_all(t_in: np.ndarray, z_in: np.ndarray, q_in: np.ndarray, q: np.ndarray, r: np.ndarray,
                  control_dt: float, hmax: float) -> np.ndarray:
    """Segments for a whole recording (compiled twin of InputConditioner), (m, SEG_LEN)."""
    m = t_in.shape[0]
    segs = np.zeros((m, SEG_LEN))
    x = np.zeros((N_CH, 2))
    P = np.zeros((N_CH, 2, 2))
    init_filter(x, P, z_in[0], r)
    fade = initial_fade(control_dt)
    segs[0] = next_segment(segs[0], True, t_in[0], x[:, 0].copy(), x[:, 1].copy(), q_in[0], fade, hmax)
    for j in range(1, m):
        dt = t_in[j] - t_in[j - 1]
        kf_step(x, P, dt, z_in[j], q, r)
        fade = next_fade(fade, dt, control_dt)
        segs[j] = next_segment(segs[j - 1], False, t_in[j], x[:, 0].copy(), x[:, 1].copy(), q_in[j], fade, hmax)
    return segs
