"""The console's side of the api stage, in process: the feed over a real zenoh session (the
stream's messages published on it), and the page, assets and console routes over
TestClient. The browser and a real run: tests/test_console.py."""

from __future__ import annotations

import asyncio
import json
import time

import pytest

from atlas_cueing import keys
from atlas_cueing.frames import G0
from atlas_cueing.messages import ActuatorCommand, Header, MotionCommand, VehicleState
from atlas_cueing_services.console import WEB_DIR, ConsoleFeed
from atlas_cueing_services.zsession import binary_publisher
from tests.test_api import AUTH, Api


@pytest.fixture
def api(tmp_path):
    a = Api(tmp_path)
    yield a
    a.close()


def _publish(api: Api, k: int) -> None:
    pid = api.store.current.platform_id
    h = Header(pid, 9, k, time.time_ns())
    pubs = getattr(api, "_pubs", None)
    if pubs is None:
        pubs = api._pubs = {s: binary_publisher(api.session, pid, s) for s in
                            (keys.VEHICLE_STATE, keys.MOTION_COMMAND, keys.ACTUATOR_COMMAND)}
    pubs[keys.VEHICLE_STATE].put(VehicleState(h, k * 0.01, (0.0, 0.0, -G0), (0.0, 0.0, 0.1)).encode())
    pubs[keys.MOTION_COMMAND].put(MotionCommand(h, k, h.stamp_ns, k * 0.001, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3,
                                                (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3, 0,
                                                (0.5, 0.5, 0.5)).encode())
    pubs[keys.ACTUATOR_COMMAND].put(ActuatorCommand(h, k, h.stamp_ns, k * 0.001, (0.01 * k, 0.0, 0.0), (0.0,) * 3,
                                                    (0.0,) * 3, 0, (0.5, 0.5, 0.5), (0.0,) * 3).encode())


async def _until(pred, timeout: float, what: str) -> None:
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)


def test_the_feed_sends_decoded_frames_and_a_reader_that_stops_only_loses_old_ones(api):
    feed = ConsoleFeed(api.session, api.store.current.platform_id, max_hz=60.0, queue_len=4)

    async def run() -> tuple[list[dict], dict, dict]:
        reader, stalled = feed.connect(), feed.connect()
        events = feed.events(reader)
        assert (await events.__anext__()).startswith("retry:")
        got: list[dict] = []
        k = 0
        while len(got) < 12:
            _publish(api, k)
            k += 1
            ev = await asyncio.wait_for(events.__anext__(), 10)
            got.append(json.loads(ev.removeprefix("data: ")))
        # the stalled one never read: 4 frames kept, the rest dropped and counted
        await _until(lambda: stalled.queue.put_count >= 12, 10, "frames offered to the stalled reader")
        st = feed.stats()
        await events.aclose()
        feed.disconnect(stalled)
        return got, st, feed.stats()

    assert feed.subs == []  # nobody watches: no subscriber
    got, st, after = asyncio.run(run())
    assert feed.subs == [] and feed.latest.payloads == {}  # the last one left: none again
    feed.close()
    assert all(g["vehicle"]["f"][2] == pytest.approx(-G0) and g["wheels"] == [0.5, 0.5, 0.5] for g in got)
    xs = [g["gantry"]["p"][0] for g in got]
    assert xs == sorted(xs) and xs[-1] > xs[0]  # newer and newer states
    assert [g["frame"] for g in got] == sorted({g["frame"] for g in got})
    stalled = st["clients"][1]
    assert stalled["queued"] == 4 and stalled["dropped"] == stalled["offered"] - 4 and stalled["sent"] == 0
    assert st["clients"][0]["dropped"] == 0
    assert after["clients"] == [] and after["dropped_total"] == stalled["dropped"]  # gone, still counted


def test_the_page_and_every_asset_it_names_are_served(api):
    r = api.client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    for testid in ("estop", "release", "token", "apply", "view3d", "banner", "mode"):
        assert f'data-testid="{testid}"' in r.text
    import re

    assets = [*re.findall(r'(?:src|href)="(/console/[^"]+)"', r.text), "/console/vendor/three.module.js",
              "/console/vendor/OrbitControls.js"]
    for a in assets:
        assert api.client.get(a).status_code == 200, a
    js = (WEB_DIR / "console.js").read_text()
    for path in re.findall(r'from "([^"]+)"', js) + re.findall(r"from '([^']+)'",
                                                               (WEB_DIR / "vendor" / "three.module.js").read_text()):
        assert path in ("three", "./three.core.js") or api.client.get(path).status_code == 200, path
    assert "http://" not in js and "https://" not in js  # nothing off the machine


def test_the_console_routes(api):
    form = api.client.get("/api/v1/console/form").json()
    assert form["revision"] == 1 and any(f["path"] == "cueing.tilt.gain" for f in form["fields"])
    geo = api.client.get("/api/v1/console/geometry").json()
    assert len(geo["contacts_m"]) == len(geo["drive"]) == 3 and geo["sphere_radius_m"] == pytest.approx(1.45, 1e-3)
    r = api.client.patch("/api/v1/config/cueing", json={"tilt": {"gain": 0.8}}, headers=AUTH)
    assert r.status_code == 200
    h = api.client.get("/api/v1/config/history/2").json()
    assert h["diff"] == [{"path": "cueing.tilt.gain", "old": 1.0, "new": 0.8}]
    assert h["config"]["cueing"]["tilt"]["gain"] == 0.8
    assert api.client.get("/api/v1/config/history/1").json()["diff"] is None
    assert api.client.get("/api/v1/config/history/99").status_code == 404
    assert api.client.get("/api/v1/console/stats").json()["clients"] == []
