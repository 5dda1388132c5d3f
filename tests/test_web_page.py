"""The status page at /, rendered by headless Chromium against a real api server."""

from __future__ import annotations

import random
import shutil
import subprocess

import pytest

from atlas_cueing_services.runner import free_ports
from tests.procs import Mesh, make_config, wait_for
from tests.test_api_live import _up

#: Real stage processes: the slow tier (`make test`; `make test-fast` leaves it out).
pytestmark = pytest.mark.process

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (.ci/run installs it)")
def test_status_page_shows_live_status_and_config(tmp_path, monkeypatch):
    monkeypatch.setenv("ATLAS_CUEING_API_TOKEN", "page-test-token-0123456789")
    pid = f"w{random.getrandbits(24):06x}"
    _cfg, cfg_path = make_config(tmp_path, pid)
    port = free_ports(1)[0]
    url = f"http://127.0.0.1:{port}/"
    mesh = Mesh(2, cfg_path, tmp_path)
    try:
        mesh.serve("api", "--api-port", str(port))
        mesh.serve("kinematics")
        wait_for(lambda: _up(url.rstrip("/")), 60, "the api")
        args = [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'chrome'}", "--virtual-time-budget=4000"]
        up = '<td>kinematics</td><td class="up">up</td>'
        wait_for(lambda: up in subprocess.run([*args, "--dump-dom", url], capture_output=True, text=True,
                                              timeout=60).stdout, 60, "the page to show kinematics up", step=1.0)
        dom = subprocess.run([*args, "--dump-dom", url], capture_output=True, text=True, timeout=60).stdout
        shot = tmp_path / "page.png"
        subprocess.run([*args, f"--screenshot={shot}", "--window-size=1000,800", url], capture_output=True,
                       timeout=60)
    finally:
        mesh.close()
    assert f"atlas-cueing <span id=\"pid\">{pid}</span>" in dom
    assert '<span id="rev">1</span>' in dom and "released" in dom
    assert '<td>kinematics</td><td class="up">up</td>' in dom
    assert '"beta_deg"' in dom  # the live config is shown
    assert shot.read_bytes()[:4] == b"\x89PNG"
