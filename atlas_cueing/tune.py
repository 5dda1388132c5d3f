"""Perception-based tuning of the washout (``atlas-cueing tune``).

The cost of a config on a set of recordings is, per recording r and against the classical
mode on the same recording (the hexapod baseline: the default cueing parameters in
classical mode on the config's machine, :func:`classical_reference`),

    J_r = E_w / E_w,cl + E_d / E_d,cl + T_fc / T_fc,cl

with E_w the perceived angular-velocity RMSE [rad/s], E_d the perceived specific-force
direction RMSE [deg] and T_fc the false-cue time [s] on x, y force and the three rates
(``perception.summary``); J = mean_r J_r + max_r J_r (the mean, and the worst recording
so that no flight is sacrificed). scipy.optimize's bounded Powell search minimises J over
the parameters of :data:`TUNED`, each kept inside the machine envelope's range of its
field (intersected with the search box of :data:`TUNED`), so every config it tries, and
the one it writes, passes ``envelope.check_config``. The recordings run at
``tune_hz`` (250 Hz by default: the washout filters sit below 10 rad/s) for speed; the
report judges at the config's own control rate, on the tuned recordings and on held-out
ones it never saw (the guard against overfitting).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .config import CueingConfig, PlatformConfig
from .engine import CueingEngine, VehicleRecording, replay
from .envelope import MachineEnvelope, check_config
from .perception import evaluate

#: (dotted field, element index or None, search box [lo, hi], log-scaled): what is tuned.
TUNED: tuple[tuple[str, int | None, float, float, bool], ...] = (
    ("cueing.translational.gain", 0, 0.2, 1.2, False),
    ("cueing.translational.gain", 1, 0.2, 1.2, False),
    ("cueing.translational.gain", 2, 0.1, 1.0, False),
    ("cueing.translational.hp_wn_rad_s", 0, 0.4, 3.0, True),
    ("cueing.translational.hp_wn_rad_s", 1, 0.4, 3.0, True),
    ("cueing.translational.hp_wn_rad_s", 2, 0.3, 4.0, True),
    ("cueing.rotational.hp_wn_rad_s", 0, 0.5, 3.0, True),
    ("cueing.rotational.hp_wn_rad_s", 1, 0.5, 3.0, True),
    ("cueing.rotational.hp_zeta", 0, 1.0, 3.0, True),
    ("cueing.rotational.hp_zeta", 1, 1.0, 3.0, True),
    ("cueing.tilt.rate_limit_deg_s", None, 1.0, 2.0, True),
    ("cueing.tilt.lp_wn_rad_s", None, 0.5, 8.0, True),
    ("cueing.tilt.convergence_1_s", None, 0.2, 5.0, True),
    ("cueing.tilt.compensation_gain", None, 0.0, 1.5, False),
)
# The rotational gains stay as given (1 by default): a roll or pitch onset is given at the
# vehicle's rate, and only how it is returned is tuned. The boxes keep what the cue must
# be: the high-pass's fast pole wn (zeta + sqrt(zeta^2 - 1)) <= 17.5 rad/s, an onset of at
# least ~60 ms that the canals read (tS = 0.1 s); the tilt rate at most 2 deg/s, the
# canal threshold (a tilt, or the return of an onset, is not felt as a rotation); the
# translational high-pass at >= 0.4 rad/s, so that the gantry is home within ~20 s.

SUMMARY_KEYS = ("angular_rmse_rad_s", "direction_rmse_deg", "false_cue_s")


def _get(cfg: PlatformConfig, field: str):
    obj = cfg
    for part in field.split("."):
        obj = getattr(obj, part)
    return obj


def _set(cfg: PlatformConfig, field: str, idx: int | None, value: float) -> None:
    *head, last = field.split(".")
    obj = cfg
    for part in head:
        obj = getattr(obj, part)
    if idx is None:
        setattr(obj, last, float(value))
    else:
        vec = list(getattr(obj, last))
        vec[idx] = float(value)
        setattr(obj, last, vec)


def search_box(env: MachineEnvelope) -> list[tuple[float, float]]:
    """Per tuned parameter, its search box inside the envelope's range of the field."""
    box = []
    for field, _, lo, hi, _ in TUNED:
        r = env.ranges.get(field)
        if r is not None:
            lo, hi = max(lo, r.min), min(hi, r.max)
        if lo > hi:
            raise ValueError(f"{field}: the search box is outside the machine envelope")
        box.append((lo, hi))
    return box


def _to_unit(v: float, lo: float, hi: float, log: bool) -> float:
    if log:
        return (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
    return (v - lo) / (hi - lo) if hi > lo else 0.0


def _from_unit(x: float, lo: float, hi: float, log: bool) -> float:
    x = min(max(x, 0.0), 1.0)
    if log:
        return math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo)))
    return lo + x * (hi - lo)


def with_params(cfg: PlatformConfig, x: np.ndarray, box: list[tuple[float, float]]) -> PlatformConfig:
    """``cfg`` with the tuned parameters at unit coordinates x in [0, 1]^n (of ``box``)."""
    c = cfg.model_copy(deep=True)
    for xi, (field, idx, _, _, log), (lo, hi) in zip(x, TUNED, box, strict=True):
        _set(c, field, idx, _from_unit(float(xi), lo, hi, log))
    return c


def params_of(cfg: PlatformConfig, box: list[tuple[float, float]]) -> np.ndarray:
    out = []
    for (field, idx, _, _, log), (lo, hi) in zip(TUNED, box, strict=True):
        v = _get(cfg, field)
        v = float(v if idx is None else v[idx])
        out.append(_to_unit(min(max(v, lo), hi), lo, hi, log))
    return np.array(out)


def judge_all(cfg: PlatformConfig, recs: Sequence[VehicleRecording],
              control_hz: float | None = None) -> list[dict[str, float]]:
    """``perception.summary`` of ``cfg`` on each recording (optionally at another control
    rate), the filters designed once."""
    c = cfg if control_hz is None else cfg.model_copy(
        update={"rates": cfg.rates.model_copy(update={"control_hz": control_hz})})
    p = CueingEngine.prepare(c)
    return [evaluate(c, r, replay(c, r, p))["summary"] for r in recs]


def judge(cfg: PlatformConfig, rec: VehicleRecording, control_hz: float | None = None) -> dict[str, float]:
    return judge_all(cfg, [rec], control_hz)[0]


def with_mode(cfg: PlatformConfig, mode: str) -> PlatformConfig:
    return cfg.model_copy(update={"cueing": cfg.cueing.model_copy(update={"mode": mode})})


def classical_reference(cfg: PlatformConfig) -> PlatformConfig:
    """The baseline: ``cfg``'s machine (gantry, perception, rates) with the default cueing
    parameters in classical mode, the same whatever config the tuner starts from."""
    return cfg.model_copy(update={"cueing": CueingConfig(mode="classical")})


def recording_cost(s: dict[str, float], cl: dict[str, float]) -> float:
    """J_r: the three summary figures over classical's, summed (see the module doc)."""
    return float(sum(s[k] / max(cl[k], 1e-9) for k in SUMMARY_KEYS))


@dataclass
class TuneResult:
    config: PlatformConfig
    cost_before: float
    cost_after: float
    evaluations: int
    seconds: float


def tune(cfg: PlatformConfig, recordings: Sequence[VehicleRecording], env: MachineEnvelope, mode: str = "unlimited",
         max_evaluations: int = 200, tune_hz: float = 250.0,
         progress: Callable[[int, float], None] | None = None) -> TuneResult:
    """Minimise J over :data:`TUNED` (bounded Powell, at most ``max_evaluations`` costs)."""
    from scipy.optimize import minimize

    box = search_box(env)
    base = with_mode(cfg, mode)
    classical = judge_all(classical_reference(cfg), recordings, tune_hz)
    n_eval = 0
    best: tuple[float, np.ndarray | None] = (math.inf, None)

    def cost(x: np.ndarray) -> float:
        nonlocal n_eval, best
        n_eval += 1
        c = with_params(base, x, box)
        js = [recording_cost(s, cl) for s, cl in zip(judge_all(c, recordings, tune_hz), classical, strict=True)]
        j = float(np.mean(js) + np.max(js))
        if j < best[0]:
            best = (j, x.copy())
        if progress is not None:
            progress(n_eval, best[0])
        return j

    t0 = time.perf_counter()
    x0 = params_of(base, box)
    j0 = cost(x0)
    minimize(cost, x0, method="Powell", bounds=[(0.0, 1.0)] * len(x0),
             options={"maxfev": max_evaluations, "xtol": 1e-3, "ftol": 1e-4})
    assert best[1] is not None
    out = with_params(base, best[1], box)
    check_config(out, env, "tuned config")
    return TuneResult(out, j0, best[0], n_eval, time.perf_counter() - t0)


def report(before: PlatformConfig, after: PlatformConfig, recordings: dict[str, VehicleRecording],
           tuned_on: set[str], modes: Sequence[str] = ("classical",)) -> dict:
    """Per recording: the summary of classical, of ``before`` and of ``after``, with the
    ratios to classical, at the config's control rate; ``held_out`` marks the recordings
    the tuner did not see."""
    out = {}
    for name, rec in recordings.items():
        cl = judge(classical_reference(before), rec)
        b, a = judge(before, rec), judge(after, rec)
        out[name] = {
            "held_out": name not in tuned_on,
            "classical": cl,
            "before": b,
            "after": a,
            "before_ratio": {k: b[k] / max(cl[k], 1e-9) for k in SUMMARY_KEYS},
            "after_ratio": {k: a[k] / max(cl[k], 1e-9) for k in SUMMARY_KEYS},
        }
    return out


def plot_report(rep: dict, path) -> None:
    """Bars per recording: before and after, each figure as a ratio to classical."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rep)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5), sharey=False)
    x = np.arange(len(names))
    for ax, k in zip(axes, SUMMARY_KEYS, strict=True):
        ax.bar(x - 0.2, [rep[n]["before_ratio"][k] for n in names], 0.4, label="before")
        ax.bar(x + 0.2, [rep[n]["after_ratio"][k] for n in names], 0.4, label="after")
        ax.axhline(1.0, color="0.4", lw=0.8)
        ax.set_xticks(x, [n + (" *" if rep[n]["held_out"] else "") for n in names], rotation=30, ha="right")
        ax.set_title(f"{k} / classical")
    axes[0].legend()
    fig.suptitle("tuning: before and after (* held out: not tuned on)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
