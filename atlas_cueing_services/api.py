"""The configuration REST API (FastAPI, served by uvicorn as the ``api`` stage).

Routes (a contract): ``GET /api/v1/config``; ``GET``, ``PUT``, ``PATCH
/api/v1/config/{section}``; ``POST /api/v1/config/validate``; ``GET
/api/v1/config/history``; ``POST /api/v1/config/rollback/{revision}``; ``GET
/api/v1/kinematics``; ``GET /api/v1/status``; ``POST /api/v1/safety/estop`` and
``/release``; ``GET /healthz``; a status page at ``/``.

Every write needs ``Authorization: Bearer <token>`` (401 without, 403 with a wrong one).
Changes are validated whole by the same pydantic models as the CLI (422 names the field
and the reason; nothing changes anywhere), guarded by ETag / If-Match (412 when stale),
persisted atomically (``atlas_cueing.config_store``), then published on
``atlas/<id>/config/<section>`` for the running stages; the config and the e-stop state
are also zenoh queryables, so a stage that starts later gets the current ones.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import zenoh
from fastapi import Body, Depends, FastAPI, Header, HTTPException
from fastapi.responses import HTMLResponse, JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from atlas_cueing import keys
from atlas_cueing.atomic import atomic_write_text
from atlas_cueing.config import LIVE_SECTIONS, SECTIONS, PlatformConfig
from atlas_cueing.config_store import ChangeRefusedError, ConfigStore
from atlas_cueing.jsonutil import finite_or_none
from atlas_cueing.kinematics import geometry_from_config, report

log = logging.getLogger("atlas.api")
TOKEN_ENV = "ATLAS_CUEING_API_TOKEN"


# -- the token ---------------------------------------------------------------------------------


def resolve_token(cfg: PlatformConfig, state_dir: Path, announce: bool = True) -> str:
    """$ATLAS_CUEING_API_TOKEN, else ``api.token_file``, else the one generated into the
    state directory (mode 0600, printed once when it is made, as Jupyter does)."""
    env = os.environ.get(TOKEN_ENV, "").strip()
    if env:
        return env
    if cfg.api.token_file:
        try:
            tok = Path(cfg.api.token_file).expanduser().read_text().strip()
        except OSError as err:
            raise ValueError(f"api.token_file {cfg.api.token_file!r}: cannot read: {err.strerror}") from None
        if len(tok) < 16:
            raise ValueError(f"api.token_file {cfg.api.token_file!r}: a token needs at least 16 characters")
        return tok
    path = Path(state_dir) / "api-token"
    if path.exists():
        return path.read_text().strip()
    tok = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(tok + "\n")
    if announce:
        print(f"atlas-cueing: API token (written to {path}, mode 0600):\n    {tok}", flush=True)
    return tok


# -- zenoh side ----------------------------------------------------------------------------------


class Bus:
    """What the API says to and hears from the running stages, over zenoh."""

    def __init__(self, session: zenoh.Session, platform_id: str, store: ConfigStore, state_dir: Path) -> None:
        self.session = session
        self.pid = platform_id
        self.store = store
        self.estop_path = Path(state_dir) / "estop.json"
        self.estop = {"estop": False, "reason": "", "time_s": None}
        if self.estop_path.exists():  # an e-stop outlives an api restart
            try:
                self.estop = json.loads(self.estop_path.read_text())
            except ValueError:
                log.warning("unreadable %s: treating the e-stop as engaged", self.estop_path)
                self.estop = {"estop": True, "reason": "unreadable e-stop state", "time_s": time.time()}
        self.status: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.lock = threading.Lock()
        self.config_q = session.declare_queryable(keys.config(platform_id, "*"), self._on_config_query)
        self.estop_q = session.declare_queryable(keys.key(platform_id, keys.ESTOP), self._on_estop_query)
        self.estop_pub = session.declare_publisher(keys.key(platform_id, keys.ESTOP),
                                                   encoding=zenoh.Encoding.APPLICATION_JSON)
        self.status_sub = session.declare_subscriber(keys.status(platform_id, "*"), self._on_status)
        self.alive_sub = session.liveliness().declare_subscriber(keys.alive(platform_id, "*"), self._on_alive,
                                                                 history=True)

    def section_message(self, section: str, revision: int, cfg: PlatformConfig) -> str:
        return json.dumps({"revision": revision, "section": section, "value": cfg.model_dump(mode="json")[section]})

    def publish_config(self, revision: int, old: PlatformConfig, new: PlatformConfig) -> list[str]:
        """Publish every section that changed; returns their names."""
        o, n = old.model_dump(mode="json"), new.model_dump(mode="json")
        changed = [s for s in SECTIONS if o.get(s) != n.get(s)]
        for s in changed:
            self.session.put(keys.config(self.pid, s), self.section_message(s, revision, new),
                             encoding=zenoh.Encoding.APPLICATION_JSON)
        return changed

    def _on_config_query(self, query: zenoh.Query) -> None:
        with self.store.lock:
            cfg, rev = self.store.current, self.store.revision
        for s in SECTIONS:
            k = keys.config(self.pid, s)
            if zenoh.KeyExpr(k).intersects(query.key_expr):
                query.reply(k, self.section_message(s, rev, cfg), encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_estop_query(self, query: zenoh.Query) -> None:
        query.reply(keys.key(self.pid, keys.ESTOP), json.dumps(self.estop), encoding=zenoh.Encoding.APPLICATION_JSON)

    def set_estop(self, on: bool, reason: str) -> dict:
        self.estop = {"estop": on, "reason": reason, "time_s": time.time()}
        atomic_write_text(self.estop_path, json.dumps(self.estop))
        self.estop_pub.put(json.dumps(self.estop))
        return self.estop

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = json.loads(sample.payload.to_bytes())
            with self.lock:
                self.status[st["stage"]] = {**st, "received_s": time.time()}
        except (ValueError, KeyError):
            pass

    def _on_alive(self, sample: zenoh.Sample) -> None:
        stage = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(stage)
            else:
                self.alive.discard(stage)

    def stages(self) -> dict[str, dict]:
        with self.lock:
            names = sorted(set(keys.STAGES) | set(self.status) | self.alive)
            return {n: {"alive": n in self.alive, **self.status.get(n, {})} for n in names}


# -- HTTP ----------------------------------------------------------------------------------------


class BodyLimit:
    """Refuse request bodies over ``limit`` bytes with 413, declared or streamed."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._refuse(send)
            return
        seen = 0
        refused = False

        async def counting_receive() -> Message:
            nonlocal seen, refused
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    refused = True
                    raise _TooLargeError
            return msg

        try:
            await self.app(scope, counting_receive, send)
        except _TooLargeError:
            await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body larger than {self.limit} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLargeError(Exception):
    pass


def parse_if_match(value: str | None) -> int | None:
    """The revision an If-Match names ("7", 7, W/"7"); None for absent or "*"."""
    if value is None or value.strip() == "*":
        return None
    v = value.strip().removeprefix("W/").strip('"')
    if not v.isdigit():
        raise HTTPException(400, f"If-Match {value!r} is not a revision ETag such as \"7\"")
    return int(v)


def etag(revision: int) -> dict[str, str]:
    return {"ETag": f'"{revision}"'}


def create_app(store: ConfigStore, bus: Bus, token: str) -> FastAPI:
    app = FastAPI(title="atlas-cueing configuration API", version="1",
                  description="Live configuration of an Atlas motion platform (see services/api.py).")

    def require_token(authorization: Annotated[str | None, Header()] = None) -> None:
        if not authorization:
            raise HTTPException(401, "this write needs 'Authorization: Bearer <token>'",
                                headers={"WWW-Authenticate": "Bearer"})
        scheme, _, given = authorization.partition(" ")
        if scheme.lower() != "bearer" or not given:
            raise HTTPException(401, "Authorization must be 'Bearer <token>'", headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(given.strip().encode(), token.encode()):
            raise HTTPException(403, "wrong token")

    auth = [Depends(require_token)]

    def refused(err: ChangeRefusedError) -> JSONResponse:
        return JSONResponse({"detail": err.detail}, status_code=err.status, headers=etag(store.revision))

    def change_response(revision: int, section: str | None, old: PlatformConfig) -> JSONResponse:
        new = store.current
        changed = bus.publish_config(revision, old, new)
        body: dict[str, Any] = {"revision": revision, "changed": changed,
                                "live": [s for s in changed if s in LIVE_SECTIONS],
                                "on_restart": [s for s in changed if s not in LIVE_SECTIONS]}
        if section is not None:
            body.update(section=section, value=new.model_dump(mode="json")[section])
        return JSONResponse(body, headers=etag(revision))

    @app.get("/healthz")
    def healthz() -> dict:
        return {"ok": True, "revision": store.revision, "estop": bus.estop["estop"]}

    @app.get("/api/v1/config")
    def get_config() -> JSONResponse:
        with store.lock:
            return JSONResponse({"revision": store.revision, "config": store.current.model_dump(mode="json")},
                                headers=etag(store.revision))

    @app.get("/api/v1/config/history")
    def history() -> dict:
        return {"revision": store.revision, "history": store.history()}

    @app.post("/api/v1/config/validate")
    def validate(body: Annotated[Any, Body()]) -> JSONResponse:
        """Dry run: ``{"section": s, "value": {...}, "patch": false}`` or ``{"config": {...}}``."""
        try:
            if isinstance(body, dict) and "config" in body:
                cfg = store.candidate(body["config"])
            elif isinstance(body, dict) and "section" in body and "value" in body:
                cfg = store.propose(str(body["section"]), body["value"], bool(body.get("patch", False)))
            else:
                raise ChangeRefusedError(422, [{"field": "(body)", "reason":
                                                "expected {'section', 'value'[, 'patch']} or {'config'}"}])
        except ChangeRefusedError as err:
            return refused(err)
        return JSONResponse({"valid": True, "revision": store.revision, "config": cfg.model_dump(mode="json")})

    @app.post("/api/v1/config/rollback/{revision}", dependencies=auth)
    def rollback(revision: int, if_match: Annotated[str | None, Header()] = None) -> JSONResponse:
        with store.lock:
            old = store.current
            try:
                n = store.rollback(revision, parse_if_match(if_match))
            except ChangeRefusedError as err:
                return refused(err)
            return change_response(n, None, old)

    @app.get("/api/v1/config/{section}")
    def get_section(section: str) -> JSONResponse:
        if section not in SECTIONS:
            raise HTTPException(404, f"unknown section {section!r}; sections are: {', '.join(SECTIONS)}")
        with store.lock:
            return JSONResponse({"revision": store.revision, "section": section,
                                 "value": store.current.model_dump(mode="json")[section]},
                                headers=etag(store.revision))

    def write(section: str, body: Any, patch: bool, if_match: str | None) -> JSONResponse:
        with store.lock:
            old = store.current
            try:
                n = store.apply(section, body, patch, parse_if_match(if_match))
            except ChangeRefusedError as err:
                return refused(err)
            return change_response(n, section, old)

    @app.put("/api/v1/config/{section}", dependencies=auth)
    def put_section(section: str, body: Annotated[Any, Body()],
                    if_match: Annotated[str | None, Header()] = None) -> JSONResponse:
        return write(section, body, False, if_match)

    @app.patch("/api/v1/config/{section}", dependencies=auth)
    def patch_section(section: str, body: Annotated[Any, Body()],
                      if_match: Annotated[str | None, Header()] = None) -> JSONResponse:
        return write(section, body, True, if_match)

    @app.get("/api/v1/kinematics")
    def kinematics() -> JSONResponse:
        return JSONResponse(finite_or_none(report(geometry_from_config(store.current.geometry))))

    @app.get("/api/v1/status")
    def status() -> dict:
        return {"platform_id": store.current.platform_id, "revision": store.revision, "safety": bus.estop,
                "stages": finite_or_none(bus.stages())}

    @app.post("/api/v1/safety/estop", dependencies=auth)
    def estop(body: Annotated[dict | None, Body()] = None) -> dict:
        reason = str((body or {}).get("reason", "operator"))[:200]
        log.warning("E-STOP engaged over the API: %s", reason)
        return bus.set_estop(True, reason)

    @app.post("/api/v1/safety/release", dependencies=auth)
    def release() -> dict:
        log.warning("E-STOP released over the API")
        return bus.set_estop(False, "")

    @app.get("/", response_class=HTMLResponse)
    def page() -> str:
        return STATUS_PAGE

    app.add_middleware(BodyLimit, limit=store.current.api.max_body_bytes)
    return app


STATUS_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>atlas-cueing</title>
<style>body{font-family:sans-serif;margin:2em;max-width:60em}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:.3em .6em;text-align:left}.down{color:#b00}.up{color:#070}
#estop{font-weight:bold}pre{background:#f4f4f4;padding:1em;overflow:auto}</style></head>
<body><h1>atlas-cueing <span id="pid"></span></h1>
<p>Config revision <span id="rev">?</span>. E-stop: <span id="estop">?</span></p>
<table><thead><tr><th>stage</th><th>alive</th><th>rate [Hz]</th><th>latency p50 / p99 [ms]</th>
<th>revision</th><th>last error</th></tr></thead><tbody id="stages"></tbody></table>
<h2>Configuration</h2><pre id="config"></pre>
<script>
async function refresh() {
  const s = await (await fetch('/api/v1/status')).json();
  document.getElementById('pid').textContent = s.platform_id;
  document.getElementById('rev').textContent = s.revision;
  document.getElementById('estop').textContent = s.safety.estop ? 'ENGAGED (' + s.safety.reason + ')' : 'released';
  const rows = Object.entries(s.stages).map(([n, st]) => {
    const lat = st.latency_us ? (st.latency_us.p50/1000).toFixed(2) + ' / ' + (st.latency_us.p99/1000).toFixed(2) : '';
    const err = (st.last_errors || []).slice(-1)[0] || '';
    return `<tr><td>${n}</td><td class="${st.alive ? 'up' : 'down'}">${st.alive ? 'up' : 'down'}</td>` +
      `<td>${st.rate_hz !== undefined ? st.rate_hz.toFixed(0) : ''}</td><td>${lat}</td>` +
      `<td>${st.config_revision ?? ''}</td><td>${err}</td></tr>`;
  });
  document.getElementById('stages').innerHTML = rows.join('');
  const c = await (await fetch('/api/v1/config')).json();
  document.getElementById('config').textContent = JSON.stringify(c.config, null, 2);
}
refresh(); setInterval(refresh, 1000);
</script></body></html>
"""
