"""Screenshots of the operator console for docs/: during a JSBSim flight, and during an
e-stop engaged from the console's own button (``make docs-screenshots``).

Starts ``atlas-cueing run`` (every stage, JSBSim flying its scripted sequence) in a
temporary state directory on free loopback ports, opens the console in Debian's headless
Chromium (Playwright, as the tests do), and stops the run at the end.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from atlas_cueing_services.runner import free_ports  # noqa: E402
from tests.browser import launch, why_no_browser  # noqa: E402
from tests.test_api_live import _up  # noqa: E402
from tools.plain_client import stop  # noqa: E402

TOKEN = "docs-screenshot-token-0123456789"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs"), help="where the PNGs go (default docs/)")
    ap.add_argument("--flight-s", type=float, default=25.0, help="seconds of flight before the first picture")
    args = ap.parse_args(argv)
    reason = why_no_browser()
    if reason:
        print(f"console_screenshots: {reason}", file=sys.stderr)
        return 2
    from playwright.sync_api import expect, sync_playwright

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state = Path(tempfile.mkdtemp(prefix="atlas-console-shots-"))
    api_port, zenoh_port = free_ports(2)
    url = f"http://127.0.0.1:{api_port}"
    exe = Path(sys.executable).with_name("atlas-cueing")
    run = subprocess.Popen([str(exe), "run", "--state-dir", str(state), "--api-port", str(api_port),
                            "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"],
                           env={**os.environ, "ATLAS_CUEING_API_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"},
                           stdout=(state / "run.log").open("w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 120
        while not _up(url):
            if time.monotonic() > t_end or run.poll() is not None:
                raise SystemExit(f"the run did not come up: see {state / 'run.log'}")
            time.sleep(0.5)
        with sync_playwright() as pw:
            browser = launch(pw)
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(url + "/")
            page.wait_for_function("atlasConsole.frames > 60", timeout=120_000)
            page.wait_for_timeout(args.flight_s * 1000)
            page.screenshot(path=str(out / "console-flight.png"), full_page=True)
            page.get_by_test_id("token").fill(TOKEN)
            page.get_by_test_id("token").dispatch_event("change")
            page.get_by_test_id("estop").click()
            expect(page.get_by_test_id("banner.ESTOP")).to_be_visible(timeout=30_000)
            page.wait_for_timeout(4000)  # braked to rest and holding
            page.screenshot(path=str(out / "console-estop.png"), full_page=True)
            page.get_by_test_id("release").click()
            expect(page.get_by_test_id("estop-state")).to_have_text("released", timeout=30_000)
            browser.close()
    finally:
        stop(run)
    print(f"wrote {out / 'console-flight.png'} and {out / 'console-estop.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
