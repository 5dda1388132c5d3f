"""``atlas-cueing evaluate``: every mode on one recording, metrics JSON and PNG plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .config import PlatformConfig
from .engine import VehicleRecording, replay
from .jsonutil import dumps
from .perception import AXES, ROT_AXES, cockpit_signals, evaluate, perceived, vehicle_signals
from .washout import C_P

MODES = ("classical", "unlimited", "attitude", "mpc")


def ratios(summary: dict[str, float], classical: dict[str, float]) -> dict[str, float]:
    """Each summary figure over classical's on the same flight (below 1: better); a figure
    that is 0 in classical gives 1 if it is 0 here too, else infinity."""
    out = {}
    for k, v in summary.items():
        c = classical[k]
        out[k] = float(v / c) if c > 0 else (1.0 if v == 0 else float("inf"))
    return out


def run_evaluation(cfg: PlatformConfig, rec: VehicleRecording, out_dir: Path) -> Path:
    results: dict[str, dict] = {}
    outputs: dict[str, np.ndarray] = {}
    for mode in MODES:
        c = cfg.model_copy(update={"cueing": cfg.cueing.model_copy(update={"mode": mode})})
        outputs[mode] = replay(c, rec)
        results[mode] = evaluate(c, rec, outputs[mode])
    for mode in MODES:
        results[mode]["ratio_to_classical"] = ratios(results[mode]["summary"], results["classical"]["summary"])
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = out_dir / "metrics.json"
    atomic_write_text(metrics, [dumps(results, indent=2)])
    _plots(cfg, rec, outputs, out_dir)
    return metrics


def _plots(cfg: PlatformConfig, rec: VehicleRecording, outputs: dict[str, np.ndarray], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dt = 1.0 / cfg.rates.control_hz
    lim = cfg.gantry.limits.position_m
    for mode, out in outputs.items():
        t = out[:, 0]
        pv = perceived(vehicle_signals(rec, t), cfg.perception, dt)
        pc = perceived(cockpit_signals(out), cfg.perception, dt)
        fig, ax = plt.subplots(3, 3, figsize=(13, 9), sharex=True)
        for i in range(3):
            ax[0, i].plot(t, pv.f[:, i], label="vehicle")
            ax[0, i].plot(t, pc.f[:, i], "--", label="cockpit")
            ax[0, i].set_title(f"perceived specific force {AXES[i]} [m/s^2]")
            ax[1, i].plot(t, np.degrees(pv.w[:, i]), label="vehicle")
            ax[1, i].plot(t, np.degrees(pc.w[:, i]), "--", label="cockpit")
            ax[1, i].set_title(f"perceived {ROT_AXES[i]} rate [deg/s]")
            ax[2, i].plot(t, out[:, 1 + C_P + i], color="C2")
            ax[2, i].axhline(lim[i], color="C3", lw=0.8)
            ax[2, i].axhline(-lim[i], color="C3", lw=0.8)
            ax[2, i].set_title(f"gantry {AXES[i]} [m] and its limits")
            ax[2, i].set_xlabel("t [s]")
        ax[0, 0].legend()
        fig.suptitle(f"{mode} washout")
        fig.tight_layout()
        fig.savefig(out_dir / f"{mode}.png", dpi=90)
        plt.close(fig)
