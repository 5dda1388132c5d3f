"""``atlas-cueing run``: every stage as its own process on loopback, supervised.

Stages join a zenoh full mesh on free 127.0.0.1 ports (each listens on its own and
connects to all the others, the supervisor included), so the run needs no router. The
supervisor also listens on ``zenoh.listen`` (default ``tcp/127.0.0.1:7447``): the
platform's one well-known endpoint, where ``echo``, ``serve STAGE``, simulators and
drives connect with no flags (a peer that connects there learns the stages' endpoints
from zenoh's gossip and links to them directly). A second run on the machine finds the
port taken and stops before it starts anything. A stage that dies is restarted (with
back-off) and the event logged; a one-line status shows rates, latency and drops;
Ctrl-C, SIGTERM or ``--duration`` stop everything cleanly.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from atlas_cueing import keys
from atlas_cueing.config import PlatformConfig

from .recorder import Recorder
from .zsession import open_session

log = logging.getLogger("atlas.run")

#: Start order: the drives side first, so a (re)started cueing stage can ask it where the
#: platform is; the source last.
STAGE_ORDER = ("api", "kinematics", "cueing", "source")
#: The processes of a fused control path (``stages.control_process: fused``): ``control``
#: is cueing and kinematics in one.
FUSED = {"kinematics": "control", "cueing": "control"}


def processes(stages: tuple[str, ...], control_process: str) -> tuple[str, ...]:
    """The processes that run ``stages``: cueing and kinematics fused into ``control``
    when both run and the config says so."""
    if control_process != "fused" or not {"kinematics", "cueing"} <= set(stages):
        return stages
    out: list[str] = []
    for st in stages:
        p = FUSED.get(st, st)
        if p not in out:
            out.append(p)
    return tuple(out)


def connect_args(flag: str, endpoints: list[str], own: str | None) -> list[str]:
    """``flag e`` for every endpoint but one's own: each process connects to the others."""
    out: list[str] = []
    for e in endpoints:
        if e != own:
            out += [flag, e]
    return out


class EndpointBusyError(RuntimeError):
    """A port ``run`` must listen on is taken; the message names it and how to change it."""


def tcp_hostport(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a ``tcp/HOST:PORT`` endpoint, else None."""
    proto, _, addr = endpoint.partition("/")
    if proto != "tcp" or ":" not in addr:
        return None
    host, port = addr.rsplit(":", 1)
    try:
        return host.strip("[]"), int(port.split("#", 1)[0])
    except ValueError:
        return None


def check_free(endpoints: list[str], udp: str | None = None) -> None:
    """Refuse, before anything starts, if a public TCP endpoint or the FlightGear UDP port
    is taken (by another ``run``, usually)."""
    for e in endpoints:
        hp = tcp_hostport(e)
        if hp is None:
            continue
        s = socket.socket(socket.AF_INET6 if ":" in hp[0] else socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # like zenoh: TIME_WAIT is no conflict
        try:
            s.bind(hp)
        except OSError as err:
            raise EndpointBusyError(
                f"cannot listen on {e}: port {hp[1]} is in use ({err.strerror}; another atlas-cueing run or zenoh "
                f"router?). Give this run another endpoint: --zenoh-listen tcp/127.0.0.1:PORT (config key "
                f"zenoh.listen), and connect its clients there (--zenoh-connect, zenoh.connect)") from None
        finally:
            s.close()
    if udp is not None:
        host, port = udp.rsplit(":", 1)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((host, int(port)))
        except OSError as err:
            raise EndpointBusyError(
                f"cannot receive FlightGear packets on udp {udp}: {err.strerror}. Change source.udp_listen "
                "(and the simulator's port)") from None
        finally:
            s.close()


def free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class Child:
    stage: str
    cmd: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started: float = 0.0
    backoff: float = 0.5
    next_start: float = 0.0
    exits: list[int] = field(default_factory=list)
    env: dict[str, str] | None = None  # None: the supervisor's

    def start(self) -> None:
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, env=self.env)
        self.started = time.monotonic()


class Supervisor:
    def __init__(self, cfg: PlatformConfig, config_path: Path, state_dir: Path, record_dir: Path | None = None,
                 stages: tuple[str, ...] = STAGE_ORDER, extra_args: dict[str, list[str]] | None = None,
                 child_env: dict[str, dict[str, str]] | None = None) -> None:
        """``child_env``: variables for one stage alone (the API token for the api): no
        other stage sees them, not even when the supervisor itself has them."""
        self.cfg = cfg
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.config_path = Path(config_path)
        if cfg.source.kind == "external":  # an outside program publishes vehicle/state
            stages = tuple(st for st in stages if st != "source")
        self.stages = stages  # what the status line shows
        stages = processes(stages, cfg.stages.control_process)
        ports = free_ports(len(stages) + 1)
        eps = [f"tcp/127.0.0.1:{p}" for p in ports]
        self.endpoint = eps[-1]  # the supervisor's place in the stages' mesh
        self.public = list(cfg.zenoh.listen)  # the platform's well-known endpoint(s)
        self.children: dict[str, Child] = {}
        private = {k for env in (child_env or {}).values() for k in env}
        shared = {k: v for k, v in os.environ.items() if k not in private}
        for i, st in enumerate(stages):
            cmd = [sys.executable, "-m", "atlas_cueing_services", "serve", st, "--config", str(self.config_path),
                   "--zenoh-listen", eps[i], *connect_args("--zenoh-connect", eps, eps[i]),
                   "--state-dir", str(self.state_dir), *(extra_args or {}).get(st, [])]
            self.children[st] = Child(st, cmd, env={**shared, **(child_env or {}).get(st, {})})
        try:
            self.session = open_session(cfg.zenoh, listen=[self.endpoint, *self.public], connect=eps[:-1])
        except zenoh.ZError as err:
            raise EndpointBusyError(f"cannot listen on {', '.join(self.public)}: {err}. Give this run another "
                                    "endpoint: --zenoh-listen tcp/127.0.0.1:PORT (config key zenoh.listen)") from None
        self.status: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.status_sub = self.session.declare_subscriber(keys.status(cfg.platform_id, "*"), self._on_status)
        self.alive_sub = self.session.liveliness().declare_subscriber(
            keys.alive(cfg.platform_id, "*"), self._on_alive, history=True)
        self.vehicle_count = 0  # vehicle states seen (the status line's rate of an external source)
        self._vs_mark = (time.monotonic(), 0)
        self.vehicle_hz = 0.0
        if cfg.source.kind == "external":
            self.vehicle_sub = self.session.declare_subscriber(keys.key(cfg.platform_id, keys.VEHICLE_STATE),
                                                               self._on_vehicle)
        self.recorder = Recorder(self.session, cfg.platform_id, record_dir) if record_dir else None
        self.stop_event = threading.Event()

    def _on_status(self, sample) -> None:
        try:
            st = json.loads(sample.payload.to_bytes())
            self.status[st["stage"]] = st
        except (ValueError, KeyError):
            pass

    def _on_vehicle(self, _sample) -> None:
        self.vehicle_count += 1

    def _on_alive(self, sample) -> None:
        stage = str(sample.key_expr).rsplit("/", 1)[-1]
        if str(sample.kind).endswith("PUT"):
            self.alive.add(stage)
        else:
            self.alive.discard(stage)

    def status_line(self) -> str:
        parts = []
        if self.cfg.source.kind == "external":
            now, n = time.monotonic(), self.vehicle_count
            t0, n0 = self._vs_mark
            if now - t0 >= 0.5:
                self.vehicle_hz = (n - n0) / (now - t0)
                self._vs_mark = (now, n)
            parts.append(f"vehicle/state external {self.vehicle_hz:.0f} Hz" if n else
                         "vehicle/state external: waiting for a publisher")
        for st in self.stages:
            s = self.status.get(st)
            c = self.children[st if st in self.children else FUSED[st]]
            mark = "up" if st in self.alive else "down"
            if s is None:
                parts.append(f"{st} {mark}")
                continue
            lat = s.get("latency_us") or {}
            drops = sum(v for k, v in s.get("counters", {}).items()
                        if k in ("decode_errors", "out_of_order", "foreign_platform", "invalid_commands"))
            txt = f"{st} {mark}" + (f" {s['rate_hz']:.0f} Hz" if st != "api" else f" :{s.get('port', '')}")
            if s.get("estop"):
                txt += " ESTOP"
            if lat:
                txt += f" lat {lat['p50'] / 1000:.2f}/{lat['p99'] / 1000:.2f} ms"
            if drops or s.get("gaps"):
                txt += f" drops {drops} gaps {s.get('gaps', 0)}"
            if s.get("stale"):
                txt += " STALE"
            if s.get("holding"):
                txt += " HOLD"
            if c.restarts:
                txt += f" restarts {c.restarts}"
            parts.append(txt)
        return " | ".join(parts)

    def supervise_once(self, now: float) -> None:
        for c in self.children.values():
            if c.proc is None:
                if now >= c.next_start:
                    c.start()
                continue
            rc = c.proc.poll()
            if rc is None:
                if now - c.started > 30.0:
                    c.backoff = 0.5
                continue
            c.exits.append(rc)
            c.restarts += 1
            log.warning("stage %s exited with code %s; restarting in %.1f s (restart %d)",
                        c.stage, rc, c.backoff, c.restarts)
            c.proc = None
            c.next_start = now + c.backoff
            c.backoff = min(c.backoff * 2, 10.0)

    def run(self, duration_s: float | None = None) -> int:
        def stop(signum: int, _f: object) -> None:
            self.stop_event.set()

        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGTERM, stop)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        tty = sys.stdout.isatty()
        next_line = 0.0
        from atlas_cueing.engine import warm_compiled_code

        warm_compiled_code(self.cfg)
        # The supervisor's session forwards the streams to clients in zenoh's client mode
        # (a peer links to the stages directly): it runs at the stages' priority.
        from .stage import raise_priority

        raise_priority(self.cfg.stages.nice, log)  # not the control path: no real-time priority
        try:
            for st in self.children.values():  # in start order, a beat apart
                st.start()
                time.sleep(0.3)
            while not self.stop_event.is_set():
                now = time.monotonic()
                if t_end is not None and now >= t_end:
                    break
                self.supervise_once(now)
                if now >= next_line:
                    line = self.status_line()
                    if tty:
                        sys.stdout.write("\r\x1b[2K" + line)
                    else:
                        sys.stdout.write(line + "\n")
                    sys.stdout.flush()
                    next_line = now + (0.5 if tty else 5.0)
                self.stop_event.wait(0.1)
        finally:
            self.shutdown()
            if tty:
                sys.stdout.write("\n")
        return 0

    def shutdown(self) -> None:
        procs = [c.proc for c in self.children.values() if c.proc is not None]
        for p in reversed(procs):  # source first
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self.recorder is not None:
            self.recorder.close()
        self.session.close()
        log.info("stopped: %s", ", ".join(f"{c.stage} restarts {c.restarts}" for c in self.children.values()))


def default_state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    try:
        d = Path(base) / "atlas-cueing"
        d.mkdir(parents=True, exist_ok=True)
        return d
    except OSError:
        return Path(tempfile.mkdtemp(prefix="atlas-cueing-"))
