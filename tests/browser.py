"""Debian's headless Chromium driven by Playwright for Python (never a downloaded browser),
for the console's tests and ``make docs-screenshots``."""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import tempfile

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: As root in a container: no sandbox; nothing of the browser's own phones home. WebGL by
#: SwiftShader (software), so the 3D view renders without a GPU.
FLAGS = ["--headless", "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-default-apps", "--disable-extensions",
         "--metrics-recording-only", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def why_no_browser() -> str | None:
    """Why the browser tests cannot run here (None: they can)."""
    if CHROMIUM is None:
        return "needs Debian's chromium (.ci/run installs it)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "needs playwright for Python (the dev extras)"
    return None


@functools.cache
def _low_priority_chromium() -> str:
    """A wrapper that starts Chromium as a browser on a desk would be: at a lower priority
    than the stages and unable to raise its own (as root it would give its GPU and
    compositor threads nice -8, ahead of the control path). One per process, removed at exit."""
    assert CHROMIUM is not None
    setpriv = shutil.which("setpriv")
    drop = f'{setpriv} --bounding-set -sys_nice --inh-caps -sys_nice ' if setpriv and os.geteuid() == 0 else ""
    folder = tempfile.mkdtemp(prefix="atlas-chromium-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = os.path.join(folder, "chromium")
    with open(path, "w") as fh:
        fh.write(f'#!/bin/sh\nexec {drop}nice -n 10 {CHROMIUM} "$@"\n')
    os.chmod(path, 0o755)
    return path


def launch(pw):
    """Chromium with a fresh profile (Playwright makes a new temporary one each launch), at
    a low priority (:func:`_low_priority_chromium`)."""
    return pw.chromium.launch(executable_path=_low_priority_chromium(), headless=True, args=FLAGS)
