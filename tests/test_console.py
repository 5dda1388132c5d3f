"""The operator console in a real browser (Debian's headless Chromium, driven by Playwright)
during a real run flown by JSBSim: api, kinematics, cueing and source stage processes on a
loopback zenoh mesh. One pipeline and one page for every test of this module, which run
in order (the e-stop last but one, the network and error audit of the whole session last).
"""

from __future__ import annotations

import random
import socket
import threading
import time
from dataclasses import dataclass, field

import httpx
import pytest

from atlas_cueing import keys
from atlas_cueing.messages import F_ESTOP, F_HELD, ActuatorCommand, DecodeError
from atlas_cueing_services.api import TOKEN_ENV
from atlas_cueing_services.runner import free_ports
from tests.browser import launch, why_no_browser
from tests.procs import Mesh, alive_stages, make_config, wait_for
from tests.test_api_live import _up

#: Real stage processes: the slow tier (`make test`; `make test-fast` leaves it out).
pytestmark = pytest.mark.process

TOKEN = "console-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
STAGES = {"api", "kinematics", "cueing", "source"}
#: What Chromium logs for the 422 of the invalid value the form test submits (a refusal the
#: page shows at the field, not a script error)
REFUSAL = "Failed to load resource: the server responded with a status of 422"


@dataclass
class Recorder:
    """The actuator stream as the drives get it (arrival order), and the stages' status."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    act: list[tuple[int, float, int]] = field(default_factory=list)  # (seq, t_s, flags)
    status: dict[str, dict] = field(default_factory=dict)

    def on_actuator(self, sample) -> None:
        try:
            a = ActuatorCommand.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with self.lock:
            self.act.append((a.header.seq, a.t_s, a.flags))

    def on_status(self, sample) -> None:
        import json

        st = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.status[st["stage"]] = st

    def since(self, i: int) -> list[tuple[int, float, int]]:
        with self.lock:
            return self.act[i:]

    def count(self) -> int:
        with self.lock:
            return len(self.act)


@dataclass
class Flight:
    url: str
    page: object
    rec: Recorder
    control_hz: float
    requests: list[str]
    errors: list[str]

    def stats(self) -> dict:
        return httpx.get(self.url + "/api/v1/console/stats", timeout=10).json()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    reason = why_no_browser()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import expect, sync_playwright

    # Deadlines, not rates: the browser renders in software on the same two cores as the
    # control path, which runs ahead of it (SCHED_RR and nice -10); its page can take
    # seconds to answer a click (an apply took 6.7 s here), which is no defect of the page.
    expect.set_options(timeout=30_000)
    tmp = tmp_path_factory.mktemp("console")
    pid = f"c{random.getrandbits(24):06x}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(TOKEN_ENV, TOKEN)
        # a drive watchdog of 150 ms, as in tests/test_api_live.py: what is judged is that a
        # browser adds no hold, not how a loaded 2-core machine running this suite schedules
        cfg, cfg_path = make_config(tmp, pid, stages={"command_timeout_ms": 150.0})
        port = free_ports(1)[0]
        url = f"http://127.0.0.1:{port}"
        mesh = Mesh(5, cfg_path, tmp)
        rec = Recorder()
        try:
            for stage in ("api", "kinematics", "cueing", "source"):
                mesh.serve(stage, *(("--api-port", str(port)) if stage == "api" else ()))
            s = mesh.session(cfg)
            mesh.subs.append(s.declare_subscriber(keys.key(pid, keys.ACTUATOR_COMMAND), rec.on_actuator))
            mesh.subs.append(s.declare_subscriber(keys.status(pid, "*"), rec.on_status))
            wait_for(lambda: STAGES <= alive_stages(s, pid), 90, "every stage alive")
            wait_for(lambda: _up(url), 60, "the api to answer")
            # flying: the drives follow JSBSim (commands that are not held)
            wait_for(lambda: sum(1 for a in rec.since(0) if not a[2] & F_HELD) > 1000, 90, "1 s of flight")
            with sync_playwright() as pw:
                browser = launch(pw)
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                requests: list[str] = []
                errors: list[str] = []
                page.on("request", lambda r: requests.append(r.url))
                page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
                page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}")
                        if m.type == "error" and not m.text.startswith(REFUSAL) else None)
                page.set_default_timeout(30_000)
                page.goto(url + "/")
                try:
                    yield Flight(url, page, rec, cfg.rates.control_hz, requests, errors)
                finally:
                    browser.close()
        finally:
            mesh.close()


def test_the_3d_view_renders_and_follows_the_platform_and_the_plots_update(flight):
    page = flight.page
    page.wait_for_function("atlasConsole.frames > 30 && atlasConsole.renders > 2", timeout=60_000)
    sig = page.evaluate("atlasConsole.viewSignature()")
    assert sig["lit"] > 20, f"the 3D view looks blank: {sig['lit']} of 256 cells differ from the background"
    q0 = page.evaluate("atlasConsole.lastFrame.cockpit.q")
    # the camera stays put: the picture changes because the platform moves
    page.wait_for_function(
        "(g0) => atlasConsole.viewSignature().grid.some((v, i) => Math.abs(v - g0[i]) > 24)", arg=sig["grid"],
        timeout=45_000)
    assert page.evaluate("atlasConsole.lastFrame.cockpit.q") != q0
    # orbit with the mouse
    cam0 = page.evaluate("atlasConsole.cameraPosition()")
    box = page.get_by_test_id("view3d").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 120, box["y"] + box["height"] / 2 + 30, steps=8)
    page.mouse.up()
    cam1 = page.evaluate("atlasConsole.cameraPosition()")
    assert max(abs(a - b) for a, b in zip(cam0, cam1, strict=True)) > 0.5, (cam0, cam1)
    for key in ("force", "rate", "position", "velocity", "wheels", "latency"):
        plot = page.get_by_test_id(f"plot.{key}")
        n0 = int(plot.get_attribute("data-updates"))
        png0 = plot.locator("canvas").evaluate("c => c.toDataURL()")
        page.wait_for_function(
            "([k, n0, png0]) => { const d = document.querySelector(`[data-testid='plot.${k}']`);"
            " return Number(d.dataset.updates) > n0 + 2 && d.querySelector('canvas').toDataURL() !== png0; }",
            arg=[key, n0, png0], timeout=30_000)


def test_a_browser_that_stops_reading_changes_nothing_for_the_pipeline(flight):
    """A client of the stream that never reads (a tiny receive window, no recv) is dropped
    frames, counted; the drives get one command per control tick all along, none held."""
    before = {c["id"] for c in flight.stats()["clients"]}
    frames0, t_start = flight.page.evaluate("atlasConsole.frames"), time.monotonic()
    i0 = flight.rec.count()
    gaps0 = flight.rec.status["kinematics"]["gaps"]
    host, port = flight.url.removeprefix("http://").split(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        sock.connect((host, int(port)))
        sock.sendall(f"GET /api/v1/console/stream HTTP/1.1\r\nHost: {host}:{port}\r\n\r\n".encode())

        sid: list[int] = []  # the stalled client's id, once known

        def stalled() -> dict | None:
            """The client this test connected: new since, and dropping frames (a page whose
            stream reconnects meanwhile is new too, but reads what it gets)."""
            new = [c for c in flight.stats()["clients"] if c["id"] not in before]
            if sid:
                return next((c for c in new if c["id"] == sid[0]), None)
            return max(new, key=lambda c: c["dropped"], default=None)

        wait_for(lambda: (stalled() or {}).get("dropped", 0) > 0, 90, "the stalled client to drop frames", step=0.5)
        sid.append(stalled()["id"])
        wait_for(lambda: stalled()["dropped"] >= 120, 90, "120 frames dropped for the stalled client", step=0.5)
        window = flight.rec.since(i0)
        gaps1 = flight.rec.status["kinematics"]["gaps"]
        st = stalled()
        frames1, t_end = flight.page.evaluate("atlasConsole.frames"), time.monotonic()
    finally:
        sock.close()
    # what was measured (`pytest -s`; reported, never asserted on: wall-clock rates are no test)
    print(f"\nstalled client: offered {st['offered']}, sent {st['sent']}, dropped {st['dropped']}, queued "
          f"{st['queued']}; the page got {frames1 - frames0} frames in {t_end - t_start:.1f} s; "
          f"{len(window)} actuator commands, {sum(1 for a in window if a[2] & F_HELD)} HELD")
    # the stalled client was offered frames, and they piled up at it and were dropped
    assert st["offered"] >= st["dropped"] + st["sent"] - 1 and st["queued"] <= flight.stats()["queue_frames"]
    # the reading browser kept getting frames meanwhile
    assert frames1 > frames0 + 60
    # every control tick of cueing gave the drives exactly one command, none held
    assert len(window) > 1000
    held = [(s, t) for s, t, f in window if f & F_HELD]
    base = flight.rec.since(0)[:i0]
    first = next((k for k, a in enumerate(base) if not a[2] & F_HELD), 0)  # from the first flying command
    base_held = sum(1 for a in base[first:] if a[2] & F_HELD)
    # Bounded, not zero: headless Chromium rendering WebGL in software shares the two cores
    # with the pipeline, and a scheduling stall of the drive side longer than its watchdog
    # is a brake whatever the console does (seen once in four CI runs: 9 HELD ticks in one
    # run of them; 1 % of the commands missed in another). The console must not make a
    # pattern of it.
    runs = sum(1 for k, (_s, _t, f) in enumerate(window) if f & F_HELD and (k == 0 or not window[k - 1][2] & F_HELD))
    assert len(held) <= 0.01 * len(window) and runs <= 1, (
        f"{len(held)} HELD commands in {runs} runs while a browser stalled, from seq {held[0][0]} "
        f"({base_held} in the {len(base) - first} commands of the flight before)")
    (s0, t0, _), (s1, t1, _) = window[0], window[-1]
    ticks = round((t1 - t0) * flight.control_hz)
    assert abs((s1 - s0) - ticks) <= 0.03 * ticks, (
        f"{s1 - s0} actuator commands for {ticks} control ticks "
        f"(drive-side gaps {gaps0} -> {flight.rec.status['kinematics']['gaps']})")
    assert gaps1 - gaps0 <= 0.03 * ticks, "the drive side missed motion commands that cueing sent"
    # the stream lets go of a client that left
    wait_for(lambda: sid[0] not in {c["id"] for c in flight.stats()["clients"]}, 60, "the stalled client to be gone")


def test_an_invalid_value_is_shown_at_its_field_and_changes_nothing_a_valid_one_applies(flight):
    page = flight.page
    rev0 = httpx.get(flight.url + "/api/v1/config").json()["revision"]
    n_hist = len(httpx.get(flight.url + "/api/v1/config/history").json()["history"])
    page.get_by_test_id("token").fill(TOKEN)
    page.get_by_test_id("token").dispatch_event("change")
    gain = page.get_by_test_id("config.cueing.tilt.gain")
    gain.fill("5")
    page.get_by_test_id("apply").click()
    from playwright.sync_api import expect

    expect(page.get_by_test_id("error.cueing.tilt.gain")).to_contain_text("less than or equal to 1.5")
    expect(gain).to_have_attribute("aria-invalid", "true")
    expect(page.get_by_test_id("form-msg")).to_contain_text("nothing changed")
    after = httpx.get(flight.url + "/api/v1/config").json()
    assert after["revision"] == rev0 and after["config"]["cueing"]["tilt"]["gain"] == 1.0
    assert len(httpx.get(flight.url + "/api/v1/config/history").json()["history"]) == n_hist

    gain.fill("0.8")
    t_apply = time.monotonic()
    page.get_by_test_id("apply").click()
    expect(page.get_by_test_id("form-msg")).to_contain_text(f"applied: revision {rev0 + 1} (cueing)")
    print(f"\napplied in {time.monotonic() - t_apply:.1f} s")
    expect(page.get_by_test_id("error.cueing.tilt.gain")).to_have_text("")
    after = httpx.get(flight.url + "/api/v1/config").json()
    assert after["revision"] == rev0 + 1 and after["config"]["cueing"]["tilt"]["gain"] == 0.8
    wait_for(lambda: flight.rec.status.get("cueing", {}).get("config_revision") == rev0 + 1, 30,
             "the cueing stage on the new revision")
    # the revision history shows what it changed, and rolls back
    page.get_by_test_id(f"diff.{rev0 + 1}").click()
    expect(page.get_by_test_id("diff")).to_contain_text("cueing.tilt.gain: 1 → 0.8")
    page.get_by_test_id(f"rollback.{rev0}").click()
    expect(page.get_by_test_id("control-msg")).to_contain_text(f"rolled back to {rev0}: revision {rev0 + 2}")
    expect(gain).to_have_value("1")
    assert httpx.get(flight.url + "/api/v1/config").json()["config"]["cueing"]["tilt"]["gain"] == 1.0


def test_the_estop_button_engages_and_release_releases(flight):
    page = flight.page
    from playwright.sync_api import expect

    i0 = flight.rec.count()
    page.get_by_test_id("estop").click()
    expect(page.get_by_test_id("estop-state")).to_contain_text("ENGAGED")
    expect(page.get_by_test_id("banner.ESTOP")).to_be_visible()
    assert httpx.get(flight.url + "/api/v1/status").json()["safety"]["estop"] is True
    wait_for(lambda: any(f & F_ESTOP for _, _, f in flight.rec.since(i0)), 30, "ESTOP on the actuator stream")
    page.get_by_test_id("release").click()
    expect(page.get_by_test_id("estop-state")).to_have_text("released")
    assert httpx.get(flight.url + "/api/v1/status").json()["safety"]["estop"] is False
    i1 = flight.rec.count()
    wait_for(lambda: sum(1 for _, _, f in flight.rec.since(i1) if not f & (F_ESTOP | F_HELD)) > 100, 60,
             "the drives to follow the flight again")


def test_no_request_leaves_the_machine_and_the_page_logs_no_error(flight):
    assert any(u.endswith("/console/vendor/three.module.js") for u in flight.requests)
    assert any(u.endswith("/api/v1/console/stream") for u in flight.requests)
    away = [u for u in flight.requests if not u.startswith(flight.url + "/")]
    assert away == [], f"requests off the machine: {away}"
    assert flight.errors == []
