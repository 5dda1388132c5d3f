"""The console's pure parts: the drop-oldest queue, the rate limit, the telemetry frame,
the config form from the JSON schema, and the revision diff."""

from __future__ import annotations

import math

import numpy as np
import pytest

from atlas_cueing.config import LIVE_SECTIONS, PlatformConfig, default_config
from atlas_cueing.config_form import config_diff, form_fields, unit_of
from atlas_cueing.console_feed import DropOldestQueue, LatestMessages, RateLimiter, flag_names, telemetry_frame
from atlas_cueing.frames import G0, qexp
from atlas_cueing.messages import (
    F_ESTOP,
    F_HELD,
    F_LIMITED,
    F_STALE_SOURCE,
    F_WHEEL_LIMITED,
    ActuatorCommand,
    Header,
    MotionCommand,
    VehicleState,
)

H = Header("atlas1", 7, 3, 1_000_000_000)


def test_the_queue_drops_the_oldest_and_counts():
    q = DropOldestQueue(3)
    assert [q.put(i) for i in range(5)] == [False, False, False, True, True]
    assert (len(q), q.dropped, q.put_count) == (3, 2, 5)
    assert [q.get() for _ in range(3)] == [2, 3, 4]
    with pytest.raises(IndexError):
        q.get()
    with pytest.raises(ValueError, match="at least 1"):
        DropOldestQueue(0)


def test_the_rate_limit_lets_at_most_max_hz_through():
    lim = RateLimiter(60.0)
    times = np.arange(0, 2.0, 0.001)  # a caller asking every millisecond for 2 s
    taken = [float(t) for t in times if lim.due(float(t))]
    assert 110 <= len(taken) <= 120 and np.diff(taken).min() >= 1 / 60
    lim = RateLimiter(60.0)
    assert lim.due(0.0) and not lim.due(0.01) and lim.due(1 / 60)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="max_hz"):
            RateLimiter(bad)


def test_flag_names():
    assert flag_names(0) == []
    assert flag_names(F_ESTOP | F_HELD) == ["ESTOP", "HELD"]
    assert flag_names(F_STALE_SOURCE | F_WHEEL_LIMITED | F_LIMITED) == ["STALE_SOURCE", "WHEEL_LIMITED", "LIMITED"]
    assert flag_names(1 << 10) == ["BIT10"]


def _motion(q=(1.0, 0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), Omega=(0.0, 0.0, 0.0), flags=0) -> MotionCommand:
    return MotionCommand(H, 3, 900_000_000, 1.5, (0.1, 0.0, 0.0), (0.0,) * 3, a, q, Omega, (0.0,) * 3, flags,
                         (1.0, 2.0, 3.0))


def test_the_frame_gives_the_cockpit_specific_force_and_rate_in_cockpit_axes():
    veh = VehicleState(H, 2.0, (1.0, 0.0, -G0), (0.1, 0.2, 0.3))
    act = ActuatorCommand(H, 3, 900_000_000, 1.5, (0.1, 0.2, 0.3), (0.01, 0.0, 0.0), (0.0,) * 3, F_WHEEL_LIMITED,
                          (1.0, -2.0, 3.0), (0.0,) * 3)
    f = telemetry_frame(veh, _motion(a=(2.0, 0.0, 0.0)), act, 1_000_000_000, actuator_received_ns=905_000_000)
    assert f["vehicle"]["f"] == [1.0, 0.0, -G0] and f["vehicle"]["w"] == [0.1, 0.2, 0.3]
    assert f["cockpit"]["f"] == pytest.approx([2.0, 0.0, -G0])  # level cockpit: f = a - g
    assert f["gantry"] == {"p": [0.1, 0.2, 0.3], "v": [0.01, 0.0, 0.0]} and f["wheels"] == [1.0, -2.0, 3.0]
    assert f["latency_ms"] == pytest.approx(5.0)  # arrival minus the vehicle state's stamp
    assert f["flag_names"] == ["WHEEL_LIMITED"]
    # pitched up 30 deg: gravity leans backwards in the cockpit; a yaw rate in W reads in C
    th = math.radians(30)
    q = qexp(np.array([0.0, th, 0.0]))
    f = telemetry_frame(None, _motion(q=tuple(q), Omega=(0.0, 0.0, 1.0)), None, 0)
    assert f["cockpit"]["f"] == pytest.approx([G0 * math.sin(th), 0.0, -G0 * math.cos(th)], abs=1e-4)
    assert f["cockpit"]["w"] == pytest.approx([-math.sin(th), 0.0, math.cos(th)], abs=1e-4)
    # inverted (rolled 180 deg): 1 g pushes the rider into the straps, +z
    f = telemetry_frame(None, _motion(q=(0.0, 1.0, 0.0, 0.0)), None, 0)
    assert f["cockpit"]["f"] == pytest.approx([0.0, 0.0, G0])
    assert "gantry" not in f and f["flags"] == 0
    # a command no attitude can be read from: said, and the rest of the frame still made
    f = telemetry_frame(veh, _motion(q=(0.0, 0.0, 0.0, 0.0)), act, 0)
    assert "cockpit" not in f and "norm 0" in f["errors"][0] and f["wheels"] == [1.0, -2.0, 3.0]


def test_latest_messages_decode_through_messages_and_skip_what_does_not():
    lm = LatestMessages()
    lm.put("motion", _motion().encode(), 1)
    lm.put("actuator", b"garbage", 2)
    lm.put("vehicle", _motion().encode(), 3)  # a motion command where a vehicle state belongs
    out = lm.decoded()
    assert set(out) == {"motion"} and isinstance(out["motion"], MotionCommand)
    assert lm.bad == {"actuator": 1, "vehicle": 1} and lm.received["motion"] == 1
    assert "vehicle" in lm.last_error or "actuator" in lm.last_error


# -- the config form --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fields():
    cfg = default_config()
    return form_fields(PlatformConfig.model_json_schema(), cfg.model_dump(mode="json"), LIVE_SECTIONS)


def test_every_field_has_a_dotted_path_a_unit_and_the_schema_bounds(fields):
    by = {f["path"]: f for f in fields}
    g = by["cueing.tilt.gain"]
    assert (g["kind"], g["value"], g["minimum"], g["maximum"], g["unit"]) == ("number", 1.0, 0, 1.5, "1")
    assert g["live"] and g["label"] == "tilt.gain [1]"
    assert by["cueing.tilt.rate_limit_deg_s"]["label"] == "tilt.rate_limit_deg_s [deg/s]"
    assert by["gantry.limits.position_m.2"]["label"] == "limits.position_m z [m]"
    assert by["gantry.limits.position_m.2"]["exclusiveMinimum"] == 0
    assert by["conditioning.max_body_rate_rad_s"]["unit"] == "rad/s"  # from the description's [..]
    assert by["cueing.mode"]["kind"] == "select" and by["cueing.mode"]["options"] == ["classical", "unlimited",
                                                                                      "attitude", "mpc"]
    assert by["zenoh.listen"]["kind"] == "list" and not by["zenoh.listen"]["live"]
    assert by["source.realtime"]["kind"] == "bool" and by["api.token_file"]["nullable"]
    assert "platform_id" not in by
    assert all(f["unit"] for f in fields if f["kind"] in ("number", "integer"))


def test_the_form_values_set_back_by_path_give_the_config_again(fields):
    """What the page does on apply: a copy of the config, each field set by its path."""
    import copy

    data = default_config().model_dump(mode="json")
    rebuilt = copy.deepcopy(data)
    for f in fields:
        *head, last = f["path"].split(".")
        o = rebuilt
        for p in head:
            o = o[int(p)] if p.isdigit() else o[p]
        o[int(last) if last.isdigit() else last] = f["value"]
    assert rebuilt == data
    # and every leaf of the config is in the form (but the platform id), a list of strings
    # as one field
    paths = {f["path"] for f in fields}
    leaves = {d["path"] for d in config_diff(data, _poisoned(data))}
    missing = {p for p in leaves if p not in paths and p.rsplit(".", 1)[0] not in paths}
    assert missing == {"platform_id"}


def _poisoned(d):
    if isinstance(d, dict):
        return {k: _poisoned(v) for k, v in d.items()}
    if isinstance(d, list) and d and not isinstance(d[0], dict | list):
        return [object() for _ in d]
    return object()


def test_units_from_descriptions_and_names():
    assert unit_of("x", "gain [m/s^2] (~2 g)") == "m/s^2"
    assert unit_of("control_hz") == "Hz" and unit_of("hp_wn_rad_s") == "rad/s" and unit_of("jerk_m_s3") == "m/s³"
    assert unit_of("gain") == ""


def test_config_diff_names_each_changed_leaf():
    a = default_config().model_dump(mode="json")
    b = PlatformConfig.model_validate({**a, "cueing": {**a["cueing"], "tilt": {**a["cueing"]["tilt"], "gain": 0.8},
                                                       "rotational": {**a["cueing"]["rotational"],
                                                                      "gain": [1.0, 0.5, 1.0]}}}
                                      ).model_dump(mode="json")
    assert config_diff(a, b) == [{"path": "cueing.tilt.gain", "old": 1.0, "new": 0.8},
                                 {"path": "cueing.rotational.gain.1", "old": 1.0, "new": 0.5}]
    assert config_diff(a, a) == []
    assert config_diff({"x": [1, 2]}, {"x": [1, 2, 3]}) == [{"path": "x", "old": [1, 2], "new": [1, 2, 3]}]
    assert config_diff({"x": 1}, {"y": 1}) == [{"path": "x", "old": 1, "new": None},
                                              {"path": "y", "old": None, "new": 1}]
