"""End-to-end pipeline benchmark: this process is the vehicle source at 1 kHz; cueing and
kinematics run as their own processes; a pong process gives the one-hop baseline.

e2e latency: from the publication of a vehicle state (its stamp) to the receipt of the
first actuator command computed from it (the first whose source_seq is that state's seq).
zenoh_hop_us: half the round trip of a ping through a pong process, measured alongside.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from atlas_cueing import keys
from atlas_cueing.config import PlatformConfig
from atlas_cueing.frames import G0
from atlas_cueing.messages import F_HELD, ActuatorCommand, DecodeError, Header, VehicleState

from .runner import connect_args, free_ports
from .stage import sleep_until
from .zsession import binary_publisher, open_session

PING, PONG = "bench/ping", "bench/pong"


def _percentiles(a: list[float]) -> dict[str, float]:
    x = np.asarray(a)
    if x.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}


def pong_main(argv: list[str]) -> int:
    """Echo every ping back as a pong (the hop baseline's far end)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--listen", required=True)
    ap.add_argument("--connect", action="append", default=[])
    a = ap.parse_args(argv)
    from atlas_cueing.config import load_config

    cfg = load_config(a.config)
    stop = threading.Event()
    import signal

    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(cfg.zenoh, listen=[a.listen], connect=a.connect) as s:
        pub = s.declare_publisher(keys.key(cfg.platform_id, PONG), express=True)
        s.declare_subscriber(keys.key(cfg.platform_id, PING), lambda smp: pub.put(smp.payload))
        stop.wait()
    return 0


def bench_pipeline(cfg: PlatformConfig, duration_s: float = 30.0, rate_hz: float = 1000.0) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="atlas-bench-"))
    cfg = cfg.model_copy(update={"platform_id": f"bench{random.getrandbits(16)}"})
    cfg_path = tmp / "bench.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    ports = free_ports(4)
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]  # kinematics, cueing, pong, this process
    cmds = [
        [sys.executable, "-m", "atlas_cueing_services", "serve", "kinematics", "--config", str(cfg_path),
         "--zenoh-listen", eps[0], *connect_args("--zenoh-connect", eps, eps[0])],
        [sys.executable, "-m", "atlas_cueing_services", "serve", "cueing", "--config", str(cfg_path),
         "--zenoh-listen", eps[1], *connect_args("--zenoh-connect", eps, eps[1])],
        [sys.executable, "-m", "atlas_cueing_services.bench_pipeline", "pong", "--config", str(cfg_path),
         "--listen", eps[2], *connect_args("--connect", eps, eps[2])],
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = [subprocess.Popen(c, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env) for c in cmds]
    import logging

    from .stage import raise_priority

    raise_priority(cfg.stages.nice, logging.getLogger("atlas.bench"), cfg.stages.realtime_priority)
    arrivals: list[tuple[int, int, int]] = []  # (receipt ns, source_seq, actuator seq)
    stamps: dict[int, int] = {}
    cueing_status: dict = {}
    received = [0]
    computed = [0]  # commands computed from our vehicle states (not the drives' own holds)
    hops: list[float] = []
    lock = threading.Lock()
    try:
        with open_session(cfg.zenoh, listen=[eps[3]], connect=eps[:3]) as s:
            def on_act(smp) -> None:
                now = time.time_ns()
                try:
                    a = ActuatorCommand.decode(smp.payload.to_bytes())
                except DecodeError:
                    return
                with lock:
                    received[0] += 1
                    arrivals.append((now, a.source_seq, a.header.seq))
                    if not a.flags & F_HELD and a.source_stamp_ns > 0:
                        computed[0] += 1

            def on_pong(smp) -> None:
                t0 = int.from_bytes(smp.payload.to_bytes()[:8], "little")
                hops.append((time.perf_counter_ns() - t0) / 2000.0)

            def on_status(smp) -> None:
                import json

                cueing_status.update(json.loads(smp.payload.to_bytes()))

            s.declare_subscriber(keys.key(cfg.platform_id, keys.ACTUATOR_COMMAND), on_act)
            s.declare_subscriber(keys.status(cfg.platform_id, "cueing"), on_status)
            s.declare_subscriber(keys.key(cfg.platform_id, PONG), on_pong)
            pub = binary_publisher(s, cfg.platform_id, keys.VEHICLE_STATE)
            ping = s.declare_publisher(keys.key(cfg.platform_id, PING), express=True)
            # wait until the chain answers (processes start, numba loads its cache)
            stream = random.getrandbits(32)
            t_wait = time.monotonic() + 60.0
            seq = 0
            while time.monotonic() < t_wait and computed[0] < 100:
                h = Header(cfg.platform_id, stream, seq, time.time_ns())
                pub.put(VehicleState(h, seq / rate_hz, (0.0, 0.0, -G0), (0.0, 0.0, 0.0)).encode())
                seq += 1
                time.sleep(1.0 / rate_hz)
            time.sleep(0.5)
            with lock:
                arrivals.clear()
                received[0] = 0
            c0 = dict(cueing_status.get("counters", {}))
            # the measured run: a vehicle gently manoeuvring at rate_hz, a ping every 10 ms
            start_seq = seq
            never = threading.Event()
            t0 = time.monotonic()
            n = int(duration_s * rate_hz)
            for k in range(n):
                sleep_until(t0 + k / rate_hz, never)
                t = seq / rate_hz
                f = (0.5 * math.sin(0.7 * t), 0.3 * math.sin(0.4 * t), -G0)
                w = (0.05 * math.sin(0.5 * t), 0.05 * math.cos(0.3 * t), 0.2)
                h = Header(cfg.platform_id, stream, seq, time.time_ns())
                stamps[seq] = h.stamp_ns
                pub.put(VehicleState(h, t, f, w).encode())
                seq += 1
                if k % 10 == 5:
                    ping.put(time.perf_counter_ns().to_bytes(8, "little"))
            time.sleep(1.0 / cfg.stages.status_hz + 0.3)
            c1 = dict(cueing_status.get("counters", {}))
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
    sent = seq - start_seq
    # Each state's latency: to the first actuator command computed after it was pushed, the
    # first to arrive whose source_seq >= its seq (two states can meet in one tick).
    lat: list[float] = []
    next_k = start_seq
    act_seqs = []
    for rx, src, aseq in sorted(arrivals):
        act_seqs.append(aseq)
        while next_k <= src and next_k < seq:
            if next_k in stamps:
                lat.append((rx - stamps[next_k]) / 1000.0)
            next_k += 1
    act_seqs.sort()
    act_lost = int(act_seqs[-1] - act_seqs[0] + 1 - len(act_seqs)) if act_seqs else 0
    vehicle_received = c1.get("received", 0) - c0.get("received", 0)
    e2e = _percentiles(lat)
    hop = _percentiles(hops)
    return {
        "e2e_latency_us": e2e,
        "sent": sent,
        "received": int(vehicle_received),
        "vehicle_states_with_a_command": len(lat),
        "actuator_commands_received": received[0],
        "actuator_commands_lost": act_lost,
        "duration_s": duration_s,
        "zenoh_hop_us": {"p50": hop["p50"], "p99": hop["p99"]},
        "e2e_p50_over_hop_p50": e2e["p50"] / hop["p50"] if hop["p50"] else None,
    }


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "pong":
        sys.exit(pong_main(sys.argv[2:]))
    sys.exit(2)
