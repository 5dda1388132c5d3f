"""``atlas-cueing router``: zenoh's own router mode, for setups across hosts."""

from __future__ import annotations

import signal
import threading

from atlas_cueing.config import ZenohConfig

from .zsession import open_session


def run_router(zc: ZenohConfig, listen: list[str]) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(zc, listen=listen, connect=[], mode="router") as s:
        print(f"zenoh router {s.zid()} listening on {', '.join(listen)}", flush=True)
        stop.wait()
    return 0
