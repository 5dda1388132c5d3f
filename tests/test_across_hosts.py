"""The pipeline across hosts (docs/deploy.md): network namespaces as the machines, mutual
TLS and the routers' access control between them, two sites' routers linked.

  site A router (ns r)  <- cueing + source (ns c), api (ns a)
      ^ tls
  site B router (ns k)  <- kinematics, the drive side (ns k), an operator's echo (ns a)

Site A's router is killed mid-flight: the drives hold on their watchdog, every stage
reconnects by itself when the router is back, and the flight resumes within the gantry's
velocity limit (no jump)."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from netns import Hosts, netns_unavailable
from procs import make_config, stop_procs, tls_zenoh, wait_for
from test_pipeline import write_maneuver

from atlas_cueing import keys
from atlas_cueing.messages import F_HELD
from atlas_cueing_services.certs import make_all

_why = netns_unavailable() or (None if shutil.which("openssl") else "openssl is not installed")
pytestmark = [pytest.mark.process, pytest.mark.skipif(_why is not None, reason=str(_why))]
PID = "xhost"
PORT = 7447


class JsonLines:
    """The JSON lines a process writes to a file, parsed as they come."""

    def __init__(self, path: Path) -> None:
        self.path, self.pos, self.rows = path, 0, []

    def read(self) -> list[dict]:
        with self.path.open() as fh:
            fh.seek(self.pos)
            for line in fh:
                if not line.endswith("\n"):
                    break
                self.pos += len(line)
                self.rows.append(json.loads(line))
        return self.rows


def test_the_pipeline_across_hosts_rides_through_a_router_restart(tmp_path):
    hosts = Hosts(["r", "k", "c", "a"])
    procs: dict[str, subprocess.Popen] = {}
    try:
        _run(tmp_path, hosts, procs)
    finally:
        stop_procs(list(procs.values()))
        hosts.close()


def _run(tmp: Path, hosts: Hosts, procs: dict[str, subprocess.Popen]) -> None:
    certs = tmp / "certs"
    make_all(certs, router_hosts=[hosts.addr["r"], hosts.addr["k"]])
    base, _ = make_config(tmp, PID, rates={"control_hz": 250.0})
    site_a, site_b = (f"tls/{hosts.addr[h]}:{PORT}" for h in ("r", "k"))

    def config(identity: str, router: str | None) -> Path:
        cfg = tls_zenoh(base, certs, identity, connect=[router] if router else [], listen=[])
        path = tmp / f"{identity}.yaml"
        path.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
        return path

    def start(name: str, host: str, *args: str) -> Path:
        log = tmp / f"{name}.log"
        procs[name] = subprocess.Popen([*hosts.exec(host), sys.executable, "-m", "atlas_cueing_services", *args],
                                       stdin=subprocess.DEVNULL, stdout=log.open("a"), stderr=subprocess.STDOUT,
                                       cwd=tmp)
        return log

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(tmp.glob("*.log")))

    router_cfg = config("router", None)

    def start_router_a() -> None:
        log = tmp / "router-a.log"
        n = log.read_text().count("listening on") if log.exists() else 0
        start("router-a", "r", "router", "--config", str(router_cfg), "--listen", site_a)
        wait_for(lambda: log.read_text().count("listening on") > n, 30, "router A listening")

    start_router_a()
    log_b = start("router-b", "k", "router", "--config", str(router_cfg), "--listen", site_b, "--connect", site_a)
    wait_for(lambda: "listening on" in log_b.read_text(), 30, "router B listening")
    for stage, host, router in (("kinematics", "k", site_b), ("api", "a", site_a), ("cueing", "c", site_a)):
        extra = ["--api-port", "8000"] if stage == "api" else []
        start(stage, host, "serve", stage, "--config", str(config(stage, router)), "--state-dir", str(tmp), *extra)
    operator = str(config("operator", site_b))
    for name, key in (("status", keys.status(PID, "*")), ("actuator", keys.key(PID, keys.ACTUATOR_COMMAND))):
        procs[name] = subprocess.Popen([*hosts.exec("a"), sys.executable, "-m", "atlas_cueing_services", "echo", key,
                                        "--json", "--config", operator],
                                       stdin=subprocess.DEVNULL, stdout=(tmp / f"{name}.jsonl").open("w"),
                                       stderr=(tmp / f"{name}-echo.log").open("w"))
    csv = write_maneuver(tmp, "coordinated_turn", 60.0)
    start("source", "c", "serve", "source", "--config", str(config("source", site_a)), "--state-dir", str(tmp),
          "--source-file", str(csv))
    status, actuator = JsonLines(tmp / "status.jsonl"), JsonLines(tmp / "actuator.jsonl")

    def last(stage: str) -> dict:
        rows = [r["json"] for r in status.read() if r["key"].endswith("/" + stage)]
        return rows[-1] if rows else {}

    def flowing() -> bool:
        k = last("kinematics")
        return bool(k.get("latency_us")) and not k.get("holding") and last("cueing").get("rate_hz", 0) > 0

    for name, p in procs.items():
        assert p.poll() is None, f"{name} exited {p.returncode}\n{logs()}"
    try:
        wait_for(flowing, 180, "vehicle states through cueing to the drives across the namespaces")
    except AssertionError:
        raise AssertionError(logs()) from None
    # two seconds of flight, then the e2e latency the drive side measured (vehicle state
    # stamped by the source -> actuator command; one clock: the namespaces share a kernel)
    wait_for(lambda: sum(1 for r in actuator.read() if not r["flags"] & F_HELD) > 500, 60, "two seconds of flight")
    lat = last("kinematics")["latency_us"]
    print(f"\ne2e vehicle state -> actuator command across namespaces, 2 routers: "
          f"p50 {lat['p50'] / 1000:.2f} ms p99 {lat['p99'] / 1000:.2f} ms")
    health = subprocess.run([*hosts.exec("a"), sys.executable, "-c",
                             "import urllib.request;print(urllib.request.urlopen('http://127.0.0.1:8000/healthz',"
                             "timeout=5).read().decode())"], capture_output=True, text=True, timeout=30)
    assert health.returncode == 0, health.stderr

    # site A's router dies: the drives (site B) lose their commands and hold
    n_before = len(actuator.read())
    procs["router-a"].send_signal(signal.SIGKILL)
    procs["router-a"].wait()
    wait_for(lambda: last("kinematics").get("holding"), 30, "the drives holding on their watchdog")
    held = len(actuator.read())
    assert any(r["flags"] & F_HELD for r in actuator.rows[n_before:held]), "no held actuator command"
    # back: every stage reconnects on its own, the drives follow commands again
    start_router_a()
    try:
        wait_for(lambda: any(not r["flags"] & F_HELD for r in actuator.read()[held:]) and flowing(), 60,
                 "the flight resuming after the router restart")
    except AssertionError:
        raise AssertionError(logs()) from None
    wait_for(lambda: sum(1 for r in actuator.read()[held:] if not r["flags"] & F_HELD) > 250, 60,
             "a second of the resumed flight")
    for name, p in procs.items():
        assert p.poll() is None, f"{name} exited {p.returncode}\n{logs()}"
    # no jump: between any two commands the drives got (some may be missed) the gantry moved
    # within its velocity limit over the time between them, through the hold and the
    # resumption alike (the drive side tracks back to a cueing stage that moved on)
    rows = actuator.read()
    wall = np.array([r["header"]["stamp_ns"] for r in rows]) * 1e-9
    p = np.array([r["axis_pos"] for r in rows])
    dt = np.maximum(np.diff(wall), 1.0 / base.rates.control_hz)
    step = np.abs(np.diff(p, axis=0))
    allowed = np.array(base.gantry.limits.velocity_m_s) * dt[:, None] * 1.01 + 1e-6
    assert (step <= allowed).all(), (step - allowed).max(axis=0)
    resumed = [r for r in rows[held:] if not r["flags"] & F_HELD]
    assert np.ptp([r["axis_pos"] for r in resumed], axis=0).max() > 1e-4
