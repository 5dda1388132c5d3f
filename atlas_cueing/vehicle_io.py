"""Vehicle recordings in, motion commands out: CSV files, validated at the edge.

Input columns (a header row; extra columns ignored): ``t`` [s, strictly increasing,
irregular spacing allowed]; ``fx, fy, fz`` [m/s^2, specific force in body axes, x fwd,
y right, z down; level flight fz = -9.80665]; ``p, q, r`` [rad/s, body rates];
``phi, theta, psi`` [rad, Z-Y-X Euler angles; needed by ``attitude`` mode].

A bad file is refused with the row and the column named; nothing is written.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .cli_common import InputError
from .engine import VehicleRecording
from .frames import G0, quaternion_from_euler
from .messages import COMMAND_ROW, VEHICLE_TABLE

#: t, then the vehicle state's f_B and w_B columns (fx, fy, fz, p, q, r)
REQUIRED = ("t", *VEHICLE_TABLE.columns(names=("f_B", "w_B")))
ATTITUDE = ("phi", "theta", "psi")
#: Plausibility limits: beyond these a value is a unit or encoding error, not a vehicle.
MAX_SPECIFIC_FORCE_M_S2 = 30.0 * G0
MAX_RATE_RAD_S = 50.0
MAX_ANGLE_RAD = 1.0e4  # unwrapped headings and roll angles are allowed


def read_vehicle_csv(path: str | Path, need_attitude: bool = False) -> VehicleRecording:
    """Read and validate a vehicle CSV. Rows are numbered as in the file (header = 1)."""
    p = Path(path)
    try:
        fh = p.open(newline="")
    except OSError as err:
        raise InputError(f"{p}: cannot read: {err.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputError(f"{p}: empty file (expected a header row)") from None
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise InputError(f"{p}: missing column(s) {', '.join(missing)} in the header {header}")
        has_att = all(c in header for c in ATTITUDE)
        if need_attitude and not has_att:
            raise InputError(f"{p}: attitude mode needs columns phi, theta, psi; the header has {header}")
        cols = list(REQUIRED) + (list(ATTITUDE) if has_att else [])
        idx = [header.index(c) for c in cols]
        rows: list[list[float]] = []
        for line, rec in enumerate(reader, start=2):
            if not rec or all(not x.strip() for x in rec):
                continue
            vals = []
            for c, i in zip(cols, idx, strict=True):
                if i >= len(rec):
                    raise InputError(f"{p}: row {line}, column {c}: missing value")
                cell = rec[i].strip()
                try:
                    v = float(cell)
                except ValueError:
                    raise InputError(f"{p}: row {line}, column {c}: not a number: {cell!r}") from None
                if not math.isfinite(v):
                    raise InputError(f"{p}: row {line}, column {c}: {cell} is not a finite number")
                vals.append(v)
            _check_row(p, line, cols, vals)
            if rows and vals[0] <= rows[-1][0]:
                raise InputError(
                    f"{p}: row {line}, column t: time {vals[0]!r} s does not increase (previous {rows[-1][0]!r} s)"
                )
            rows.append(vals)
    if len(rows) < 2:
        raise InputError(f"{p}: need at least 2 data rows, got {len(rows)}")
    a = np.asarray(rows)
    if has_att:
        q = quaternion_from_euler(a[:, 7], a[:, 8], a[:, 9])
    else:
        q = np.tile([1.0, 0.0, 0.0, 0.0], (len(a), 1))
    return VehicleRecording(t=a[:, 0].copy(), f_B=a[:, 1:4].copy(), w_B=a[:, 4:7].copy(), q_NB=q)


def _check_row(p: Path, line: int, cols: list[str], vals: list[float]) -> None:
    for c, v in zip(cols, vals, strict=True):
        if c in ("fx", "fy", "fz") and abs(v) > MAX_SPECIFIC_FORCE_M_S2:
            raise InputError(
                f"{p}: row {line}, column {c}: {v:g} m/s^2 is beyond {MAX_SPECIFIC_FORCE_M_S2:g} m/s^2 (30 g); "
                "is it in ft/s^2 or another unit?")
        elif c in ("p", "q", "r") and abs(v) > MAX_RATE_RAD_S:
            raise InputError(f"{p}: row {line}, column {c}: {v:g} rad/s is beyond {MAX_RATE_RAD_S:g} rad/s; "
                             "is it in deg/s?")
        elif c in ATTITUDE and abs(v) > MAX_ANGLE_RAD:
            raise InputError(f"{p}: row {line}, column {c}: {v:g} rad is not a plausible angle")


#: The commands CSV contract: t, then these fields of the engine command row (``COMMAND_ROW``);
#: the sphere's angular acceleration is not in it.
COMMAND_CSV_FIELDS = ("p", "v", "a", "q_WC", "Omega", "wheels")


def command_header(n_wheels: int) -> list[str]:
    return ["t", *COMMAND_ROW.columns(n_wheels, COMMAND_CSV_FIELDS)]


def command_columns(out: np.ndarray, n_wheels: int) -> np.ndarray:
    """The CSV columns of an engine output (t, then the command row): t, p, v, a, q_WC, Omega, wheel speeds."""
    keep = [0, *(1 + i for i in COMMAND_ROW.indices(COMMAND_CSV_FIELDS, n_wheels))]
    return out[:, keep]


def write_commands_csv(path: str | Path, chunks: Iterable[np.ndarray], n_wheels: int) -> int:
    """Write engine output (an array or chunks of one) as the commands CSV; returns rows."""
    if isinstance(chunks, np.ndarray):
        chunks = [chunks]
    count = 0

    def lines() -> Iterable[str]:
        nonlocal count
        yield ",".join(command_header(n_wheels)) + "\n"
        for c in chunks:
            count += len(c)
            for row in command_columns(c, n_wheels):
                yield ",".join(f"{v:.9g}" for v in row) + "\n"

    atomic_write_text(Path(path), lines())
    return count


def write_vehicle_csv(path: str | Path, rec: VehicleRecording, euler: np.ndarray) -> None:
    header = ",".join((*REQUIRED, *ATTITUDE)) + "\n"
    data = np.column_stack([rec.t, rec.f_B, rec.w_B, euler])
    atomic_write_text(Path(path), [header, *(",".join(f"{v:.10g}" for v in row) + "\n" for row in data)])
