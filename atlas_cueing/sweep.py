"""Design sweep over contact latitude: written as CSV and plotted as PNG (matplotlib Agg)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .atomic import atomic_write
from .config import RingGeometry
from .kinematics import latitude_sweep

ISOTROPIC_LATITUDE_DEG = math.degrees(math.atan(math.sqrt(2.0)))


def write_sweep(ring: RingGeometry, out: Path, points: int = 80) -> tuple[Path, Path]:
    """Sweep latitudes from 2 to 88 deg (plus the isotropic one); write sweep.csv and sweep.png."""
    lat = np.unique(np.append(np.linspace(2.0, 88.0, max(points, 3)), ISOTROPIC_LATITUDE_DEG))
    cols = latitude_sweep(ring, lat)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out / "sweep.csv", out / "sweep.png"
    names = list(cols)

    def write_csv(fh) -> None:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(len(lat)):
            w.writerow([f"{cols[k][i]:.9g}" for k in names])

    atomic_write(csv_path, write_csv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    x = cols["latitude_deg"]
    axes[0].semilogy(x, np.abs(cols["det_exact"]), label="exact")
    axes[0].semilogy(x, np.abs(cols["det_paper"]), "--", label="paper Eq. 14")
    axes[0].set_ylabel("|det J|")
    axes[1].semilogy(x, cols["condition_number_exact"], label="exact")
    axes[1].semilogy(x, cols["condition_number_paper"], "--", label="paper Eq. 12")
    axes[1].set_ylabel("condition number")
    axes[2].plot(x, cols["paper_worst_direction_error_deg"], color="C3")
    axes[2].set_ylabel("paper model: worst\ndirection error [deg]")
    axes[2].set_xlabel("contact latitude [deg]")
    for ax in axes:
        ax.axvline(ISOTROPIC_LATITUDE_DEG, color="0.6", lw=0.8, ls=":")
        ax.grid(True, alpha=0.3)
    axes[0].legend()
    axes[1].legend()
    fig.suptitle(f"Atlas ring, {len(ring.beta_deg)} wheels at {ring.beta_deg} deg; "
                 f"dotted: atan(sqrt 2) = {ISOTROPIC_LATITUDE_DEG:.4f} deg")
    fig.tight_layout()
    atomic_write(png_path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
    plt.close(fig)
    return csv_path, png_path
