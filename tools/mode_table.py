"""The modes side by side on the project's manoeuvres and JSBSim flights (docs/cueing.md).

    python tools/mode_table.py [FLIGHT.csv ...] [--json OUT.json]

Classical is the hexapod baseline (the pydantic defaults of ``cueing``, classical mode);
unlimited and mpc run the embedded default config in that mode. Each figure (angular RMSE
[rad/s] / direction RMSE [deg] / false-cue time [s]) and, for the other modes, its ratio
to classical on the same recording, judged by ``atlas_cueing.perception.evaluate``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from atlas_cueing.config import CueingConfig, default_config
from atlas_cueing.engine import replay
from atlas_cueing.maneuvers import maneuver
from atlas_cueing.perception import evaluate
from atlas_cueing.vehicle_io import read_vehicle_csv

MANEUVERS = ("coordinated_turn", "surge_step", "aileron_roll", "loop", "yaw_spin", "negative_g")
KEYS = ("angular_rmse_rad_s", "direction_rmse_deg", "false_cue_s")


def configs():
    base = default_config()
    classical = base.model_copy(deep=True)
    classical.cueing = CueingConfig(mode="classical")
    out = {"classical": classical}
    for mode in ("unlimited", "mpc"):
        c = base.model_copy(deep=True)
        c.cueing.mode = mode
        out[mode] = c
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="*")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    recs = {n: maneuver(n) for n in MANEUVERS}
    for f in a.flights:
        recs[Path(f).stem] = read_vehicle_csv(f)
    cfgs = configs()
    table: dict[str, dict[str, dict[str, float]]] = {}
    print("| recording | classical ang / dir / false | unlimited (ratios) | mpc (ratios) |")
    print("|---|---|---|---|")
    for name, rec in recs.items():
        row = {mode: evaluate(c, rec, replay(c, rec))["summary"] for mode, c in cfgs.items()}
        table[name] = row
        cl = row["classical"]

        ratios = {m: " / ".join("-" if cl[k] == 0 else f"{row[m][k] / cl[k]:.2f}" for k in KEYS)
                  for m in ("unlimited", "mpc")}
        print(f"| {name} | {cl[KEYS[0]]:.3f} / {cl[KEYS[1]]:.2f} / {cl[KEYS[2]]:.1f} | {ratios['unlimited']} | "
              f"{ratios['mpc']} |", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
