"""The pure core imports no I/O framework: zenoh, FastAPI, uvicorn, starlette."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import atlas_cueing

FORBIDDEN = ("zenoh", "fastapi", "uvicorn", "starlette")


def test_core_modules_import_no_io_framework():
    mods = [m.name for m in pkgutil.walk_packages(atlas_cueing.__path__, "atlas_cueing.")]
    assert "atlas_cueing.kinematics" in mods
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "from atlas_cueing.cli import build_parser; build_parser()\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}]\n"
        "print(','.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"the core pulled in: {r.stdout.strip()}"


def test_core_source_has_no_io_import_statements():
    import pathlib
    import re

    pat = re.compile(r"^\s*(import|from)\s+(" + "|".join(FORBIDDEN) + r")\b", re.M)
    for f in pathlib.Path(atlas_cueing.__file__).parent.rglob("*.py"):
        assert not pat.search(f.read_text()), f
