"""Washout and perception filters: designed as transfer functions with python-control,
discretised with ``control.c2d`` (method named, Tustin pre-warped at the filter's natural
frequency), and run

* per tick by a compiled transposed direct form II step (:func:`tdf2_step`), and
* over whole recordings by ``scipy.signal.lfilter`` (:meth:`DiscreteFilter.filter`).

Each discrete filter keeps its ``dt`` and discretisation method, as python-control does.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
from scipy import signal

from .jit import compiled, flush

#: Highest filter order the compiled bank carries (3rd-order heave/translational washout).
MAX_ORDER = 3

_C2D_METHOD = {"tustin": "bilinear", "zoh": "zoh", "foh": "foh"}


@dataclass(frozen=True)
class DiscreteFilter:
    """A SISO discrete filter y/u = b(z)/a(z), a[0] = 1, with its timebase.

    continuous: the python-control design it came from; dt [s]; method: c2d method;
    prewarp_rad_s: Tustin pre-warp frequency (None if not pre-warped).
    """

    b: np.ndarray
    a: np.ndarray
    dt: float
    method: str
    prewarp_rad_s: float | None
    continuous: control.TransferFunction

    @property
    def dc_gain(self) -> float:
        """H(s = 0) of the continuous design (Tustin, ZOH and FOH all keep it)."""
        return float(np.real(control.dcgain(self.continuous)))

    @property
    def order(self) -> int:
        return len(self.a) - 1

    def padded(self) -> tuple[np.ndarray, np.ndarray]:
        """(b, a) zero-padded to MAX_ORDER + 1 coefficients for the compiled bank."""
        b = np.zeros(MAX_ORDER + 1)
        a = np.zeros(MAX_ORDER + 1)
        b[: len(self.b)] = self.b
        a[: len(self.a)] = self.a
        return b, a

    def filter(self, u: np.ndarray, u0: float | None = None) -> np.ndarray:
        """Filter a whole recording (scipy lfilter); starts in steady state at u0 if given."""
        zi = None
        if u0 is not None:
            z = np.zeros((1, MAX_ORDER))
            b, a = self.padded()
            tdf2_steady(b[None, :], a[None, :], z, 0, float(u0), self.dc_gain * float(u0))
            zi = z[0, : self.order]
        y = signal.lfilter(self.b, self.a, u, zi=zi)
        return y[0] if zi is not None else y

    def frequency_response(self, w: np.ndarray) -> np.ndarray:
        """Complex response at angular frequencies w [rad/s]."""
        _, h = signal.freqz(self.b, self.a, worN=np.asarray(w) * self.dt)
        return h


def discretise(sys: control.TransferFunction, dt: float, method: str, prewarp_rad_s: float | None) -> DiscreteFilter:
    """c2d with the named method; Tustin is pre-warped at ``prewarp_rad_s``."""
    if dt <= 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    m = _C2D_METHOD[method]
    pw = prewarp_rad_s if m == "bilinear" else None
    d = control.c2d(sys, dt, method=m, prewarp_frequency=pw)
    num = np.atleast_1d(np.squeeze(d.num[0][0])).astype(float)
    den = np.atleast_1d(np.squeeze(d.den[0][0])).astype(float)
    # Same length (proper), normalised a[0] = 1.
    n = max(len(num), len(den))
    num = np.concatenate([np.zeros(n - len(num)), num])
    den = np.concatenate([np.zeros(n - len(den)), den])
    b, a = num / den[0], den / den[0]
    if np.real(control.dcgain(sys)) == 0.0:
        # A washout (zero DC gain) must wash out exactly: put its zero at z = 1 back where
        # rounding of the coefficients moved it, or a sustained input leaves an offset.
        b = b - b.sum() / len(b)
    if len(a) - 1 > MAX_ORDER:
        raise ValueError(f"filter order {len(a) - 1} exceeds {MAX_ORDER}")
    if np.any(np.abs(np.roots(a)) >= 1.0):
        raise ValueError(f"discretised filter is unstable: poles {np.roots(a)}")
    return DiscreteFilter(b=b, a=a, dt=dt, method=method, prewarp_rad_s=pw, continuous=sys)


# -- Designs (continuous, python-control transfer functions) -------------------------------

s = control.tf("s")


def lowpass2(wn: float, zeta: float) -> control.TransferFunction:
    """wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    return wn**2 / (s**2 + 2 * zeta * wn * s + wn**2)


def highpass2(wn: float, zeta: float) -> control.TransferFunction:
    """s^2 / (s^2 + 2 zeta wn s + wn^2)."""
    return s**2 / (s**2 + 2 * zeta * wn * s + wn**2)


def highpass3(wn: float, zeta: float, wb: float) -> control.TransferFunction:
    """s^3 / ((s^2 + 2 zeta wn s + wn^2)(s + wb)): acceleration washout that leaves the
    gantry at home under a sustained acceleration."""
    return s**3 / ((s**2 + 2 * zeta * wn * s + wn**2) * (s + wb))


def integrate(sys: control.TransferFunction, times: int) -> control.TransferFunction:
    """sys / s^times, simplified (the washout's s^k numerator cancels the integrators)."""
    out = sys
    for _ in range(times):
        out = control.minreal(out / s, verbose=False)
    return out


def canal(tL: float, tS: float, tA: float) -> control.TransferFunction:
    """Semicircular canal: w_hat/w = (1/tS) s^2 / ((s + 1/tA)(s + 1/tL)(s + 1/tS))."""
    return (1 / tS) * s**2 / ((s + 1 / tA) * (s + 1 / tL) * (s + 1 / tS))


def otolith(K: float, tL: float, tS: float, tA: float) -> control.TransferFunction:
    """Otolith: f_hat/f = K (tA s + 1) / ((tL s + 1)(tS s + 1))."""
    return K * (tA * s + 1) / ((tL * s + 1) * (tS * s + 1))


def state_space(sys: control.TransferFunction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of a strictly proper SISO transfer function (x' = A x + B u, y = C x)."""
    num, den = (np.asarray(x, dtype=float).ravel() for x in (sys.num[0][0], sys.den[0][0]))
    A, B, C, D = signal.tf2ss(num, den)
    if np.abs(D).max(initial=0.0) > 0:
        raise ValueError("state_space: the transfer function is not strictly proper")
    return A, B[:, 0], C[0]


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation for an input held over dt [s]:
        [[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt)."""
    from scipy.linalg import expm

    n = A.shape[0]
    B2 = B.reshape(n, -1)
    M = np.zeros((n + B2.shape[1], n + B2.shape[1]))
    M[:n, :n], M[:n, n:] = A, B2
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:].reshape(B.shape)


# -- Compiled per-tick step ---------------------------------------------------------------


@compiled
def tdf2_step(b: np.ndarray, a: np.ndarray, z: np.ndarray, i: int, x: float) -> float:
    """One sample of filter i of a bank in transposed direct form II; z[i] updated in place.

    b, a: (n_filters, MAX_ORDER + 1) coefficients (a[i, 0] = 1); z: (n_filters, MAX_ORDER).
    y = b0 x + z0;  z_j = b_{j+1} x - a_{j+1} y + z_{j+1};  z_{N-1} = b_N x - a_N y.
    (Rows are indexed, not sliced: a slice per call costs more than the filter itself.)
    """
    y = b[i, 0] * x + z[i, 0]
    n = z.shape[1]
    for j in range(n - 1):
        z[i, j] = flush(b[i, j + 1] * x - a[i, j + 1] * y + z[i, j + 1])
    z[i, n - 1] = flush(b[i, n] * x - a[i, n] * y)
    return y


@compiled
def tdf2_steady(b: np.ndarray, a: np.ndarray, z: np.ndarray, i: int, x: float, y: float) -> None:
    """Set z[i] to the steady state of a constant input x with output y = H(1) x.

    The DC gain comes from the continuous design (exactly 0 for a high-pass): summing the
    discrete coefficients, sum(b) / sum(a), divides round-off by a number near 0.
    """
    n = z.shape[1]
    z[i, n - 1] = b[i, n] * x - a[i, n] * y
    for j in range(n - 2, -1, -1):
        z[i, j] = b[i, j + 1] * x - a[i, j + 1] * y + z[i, j + 1]
