from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "default.yaml"


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run the installed console script as a user would."""
    exe = Path(sys.executable).with_name("atlas-cueing")
    cmd = [str(exe), *args] if exe.exists() else [sys.executable, "-m", "atlas_cueing_services", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def cli(*args: str, timeout: float | None = None) -> subprocess.CompletedProcess:
    """The console script's ``main`` called in this process (the same parser and commands,
    without a second of interpreter start-up a call); :func:`run_cli` is the real thing."""
    import contextlib
    import io

    from atlas_cueing_services.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(args))
        except SystemExit as e:  # argparse
            rc = e.code if isinstance(e.code, int) else 2
    return subprocess.CompletedProcess(["atlas-cueing", *args], rc, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session", autouse=True)
def compiled_code_cache():
    """Compile the core once for this checkout before any test starts stage processes (on
    a cold cache each process would otherwise compile for seconds)."""
    from atlas_cueing.config import default_config
    from atlas_cueing.engine import warm_compiled_code

    warm_compiled_code(default_config())


@pytest.fixture
def paper45_yaml(tmp_path: Path) -> Path:
    """The 45 deg reference case of docs/kinematics.md: R1X = cos 45, R1Z = -sin 45, r_z = 0.1 m."""
    p = tmp_path / "p45.yaml"
    p.write_text(
        "geometry:\n  ring:\n    beta_deg: [0, 120, 240]\n"
        f"    r1x: {math.cos(math.pi / 4)!r}\n    r1z: {-math.sin(math.pi / 4)!r}\n    rz: 0.1\n"
    )
    return p
