"""``atlas-cueing router``: zenoh's own router mode, for setups across hosts.

With ``zenoh.tls`` the router speaks mutual TLS and applies the platform's access control
(:func:`atlas_cueing_services.zsession.access_control`): stages then run as zenoh clients
of it (``zenoh.mode: client``), so every message passes the router's check. Routers of
several sites link with ``--connect`` (each router's own TLS certificate is its identity).
"""

from __future__ import annotations

import signal
import threading

from atlas_cueing.config import ZenohConfig

from .zsession import open_session


def run_router(zc: ZenohConfig, listen: list[str], connect: list[str] | None = None) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(zc, listen=listen, connect=connect or [], mode="router", acl=True) as s:
        secured = "mutual TLS, access control on" if zc.tls is not None else "plain (no TLS, no access control)"
        print(f"zenoh router {s.zid()} listening on {', '.join(listen)}; {secured}", flush=True)
        stop.wait()
    return 0
