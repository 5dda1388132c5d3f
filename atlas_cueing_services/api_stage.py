"""The ``api`` stage: the FastAPI app under uvicorn, with the stage's zenoh session."""

from __future__ import annotations

import asyncio
import socket
import threading
from pathlib import Path

import uvicorn
import zenoh
from uvicorn.protocols.http.auto import AutoHTTPProtocol

from atlas_cueing.config_store import ConfigStore
from atlas_cueing.envelope import MachineEnvelope

from .api import Bus, create_app, resolve_token
from .stage import Stage

#: What one HTTP connection may have on its way to a client that does not read: the
#: kernel's send buffer (Linux doubles the number asked for) and the transport's. Beyond
#: it the console's stream drops frames for that browser (counted) instead of buffering
#: megabytes of stale ones; the JSON API's answers are far smaller.
SEND_BUFFER_BYTES = 32 * 1024
TRANSPORT_HIGH_WATER_BYTES = 32 * 1024


class BoundedSendProtocol(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
    """uvicorn's HTTP protocol with a bounded send side per connection."""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:  # type: ignore[override]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            except OSError:  # pragma: no cover - a socket that refuses keeps the kernel's default
                pass
        if isinstance(transport, asyncio.WriteTransport):
            transport.set_write_buffer_limits(high=TRANSPORT_HIGH_WATER_BYTES)
        super().connection_made(transport)  # type: ignore[arg-type]


class ApiStage(Stage):
    name = "api"
    follows_api = False

    def __init__(self, cfg, config_path: Path, state_dir: Path, port: int | None = None,
                 envelope: MachineEnvelope | None = None, **kw) -> None:
        super().__init__(cfg, **kw)
        self.store = ConfigStore(config_path, state_dir, envelope=envelope)
        self.cfg = self.store.current
        self.config_revision = self.store.revision
        self.api_token = resolve_token(self.cfg, state_dir)
        self.state_dir = state_dir
        self.port = self.cfg.api.port if port is None else port

    def open(self, session: zenoh.Session | None = None) -> None:
        super().open(session)
        assert self.session is not None
        self.bus = Bus(self.session, self.pid, self.store, self.state_dir)
        self.app = create_app(self.store, self.bus, self.api_token)
        self.server = uvicorn.Server(uvicorn.Config(self.app, host=self.cfg.api.host, port=self.port,
                                                    log_level="warning", access_log=False,
                                                    http=BoundedSendProtocol))

    def extra_status(self) -> dict:
        self.config_revision = self.store.revision
        return {"port": self.port, "estop": self.bus.estop["estop"]}

    def run(self) -> None:
        def watch() -> None:
            while not self.stop_event.wait(0.2):
                self.maybe_publish_status()
            self.server.should_exit = True

        threading.Thread(target=watch, daemon=True).start()
        self.log.info("serving on http://%s:%d (OpenAPI at /docs)", self.cfg.api.host, self.port)
        self.server.run()
        self.stop_event.set()
