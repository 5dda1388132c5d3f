"""A stall of the cueing process, as the drives see it: real processes, real zenoh.

SIGSTOP of the cueing stage for 20 ms, several times in a flight: the drives ride through
on the horizon, every actuator command on time and none HELD.
"""

from __future__ import annotations

import os
import random
import signal
import time

import numpy as np
import pytest

from atlas_cueing import keys
from atlas_cueing.messages import F_HELD, F_RIDE_THROUGH
from tests.procs import Mesh, make_config, wait_for
from tests.test_pipeline import DT, write_maneuver

pytestmark = pytest.mark.process


def test_a_20_ms_stall_of_cueing_is_invisible_at_the_drives(tmp_path):
    pid = f"r{random.getrandbits(32):08x}"
    cfg, cfg_path = make_config(tmp_path, pid, stages={"control_process": "split"})
    csv_path = write_maneuver(tmp_path, "coordinated_turn", 14.0)
    mesh = Mesh(4, cfg_path, tmp_path)
    stalls: list[tuple[float, float]] = []  # (SIGSTOP, SIGCONT) wall-clock times [s]
    try:
        mesh.serve("kinematics")
        cueing = mesh.serve("cueing")
        _s, col = mesh.watch(cfg, {"kinematics", "cueing"}, timeout=120)
        # the replay loops; the source runs until the mesh closes (the waits below are on
        # counts, and a starved machine must not end the flight before they are met)
        mesh.serve("source", "--source-file", str(csv_path), "--duration", "120")
        k_act = keys.key(pid, keys.ACTUATOR_COMMAND)
        drives = lambda: col.status.get("kinematics", {})  # noqa: E731
        wait_for(lambda: drives().get("commands_seen", 0) > 3000, 90, "the flight under way",
                 detail=lambda: mesh.log_text()[-6000:])
        # stalls of 20 ms until five of them were no longer than 30 ms (a loaded machine can
        # keep the process stopped longer than asked; those do not count)
        for _ in range(40):
            t0 = time.time()
            os.kill(cueing.pid, signal.SIGSTOP)
            time.sleep(0.02)
            os.kill(cueing.pid, signal.SIGCONT)
            stalls.append((t0, time.time()))
            if sum(b - a <= 0.030 for a, b in stalls) >= 5:
                break
            time.sleep(0.3)
        seen = drives().get("commands_seen", 0)
        wait_for(lambda: drives().get("commands_seen", 0) > seen + 500, 30, "commands after the stalls")
        wait_for(lambda: drives().get("counters", {}).get("ride_throughs", 0) >= 1, 10, "ride-throughs counted")
        with col.lock:
            act = list(col.msgs[k_act])  # (receipt time, actuator command)
        counters = drives().get("counters", {})
    finally:
        mesh.close()
    judged = [(a, b) for a, b in stalls if b - a <= 0.030]
    assert len(judged) >= 5, stalls
    # the drives' own count of brake events: none, whatever this process received
    assert counters.get("holds", 0) == 0, (counters, mesh.log_text())
    by_seq = sorted((m for _t, m in act), key=lambda m: m.header.seq)
    stamp = np.array([m.header.stamp_ns * 1e-9 for m in by_seq])
    seq = np.array([m.header.seq for m in by_seq])
    for a, b in judged:
        # the drive side's stream across the stall, by its own stamps and sequence numbers:
        # this process runs behind the stages' real-time priority and may miss commands (a
        # loop run got 18 of the window's 225), so the drives' output is counted by seq, from
        # the last command seen before the stop to the first seen 200 ms after the stall
        i0 = int(np.searchsorted(stamp, a)) - 1
        i1 = int(np.searchsorted(stamp, b + 0.2))
        assert 0 <= i0 and i1 < len(seq), (a, b, "no command seen around the stall")
        span_s = stamp[i1] - stamp[i0]
        assert seq[i1] - seq[i0] >= 0.9 * span_s / DT, (seq[i1] - seq[i0], span_s)  # kept coming, at the rate
        window = by_seq[i0:i1 + 1]
        assert not any(m.flags & F_HELD for m in window), (b - a, mesh.log_text())
    assert counters["ride_throughs"] >= 1


def test_a_fused_control_process_is_both_stages_to_everyone_else(tmp_path):
    """``serve control``: cueing and the drive side in one process. Both stages are alive
    and report, both streams are published, the drives follow cueing's commands."""
    pid = f"f{random.getrandbits(32):08x}"
    cfg, cfg_path = make_config(tmp_path, pid, stages={"control_process": "fused"})
    csv_path = write_maneuver(tmp_path, "coordinated_turn", 8.0)
    mesh = Mesh(3, cfg_path, tmp_path)
    try:
        control = mesh.serve("control")
        _s, col = mesh.watch(cfg, {"kinematics", "cueing"}, timeout=120)
        mesh.serve("source", "--source-file", str(csv_path), "--duration", "120")
        wait_for(lambda: col.status.get("kinematics", {}).get("commands_seen", 0) > 2000, 90, "the flight",
                 detail=lambda: f"status: {col.status}\n{mesh.log_text()[-6000:]}")
        status = dict(col.status)
        motion = col.get(keys.key(pid, keys.MOTION_COMMAND))
        act = col.get(keys.key(pid, keys.ACTUATOR_COMMAND))
    finally:
        mesh.close()
    assert status["kinematics"]["pid"] == status["cueing"]["pid"] == control.pid
    assert len(motion) > 2000 and len(act) > 2000
    by_t = {c.t_s: c for c in motion}
    followed = [a for a in act if a.t_s in by_t and not a.flags & (F_HELD | F_RIDE_THROUGH)]
    assert len(followed) > 1500
    assert all(a.source_seq == by_t[a.t_s].source_seq for a in followed)
