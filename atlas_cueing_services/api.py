"""The configuration REST API (FastAPI, served by uvicorn as the ``api`` stage).

Routes (a contract): ``GET /api/v1/config``; ``GET``, ``PUT``, ``PATCH
/api/v1/config/{section}``; ``POST /api/v1/config/validate``; ``GET
/api/v1/config/history``; ``POST /api/v1/config/rollback/{revision}``; ``GET
/api/v1/kinematics``; ``GET /api/v1/status``; ``POST /api/v1/safety/estop`` and
``/release``; ``GET /api/v1/envelope``; ``GET /healthz``; the operator console at ``/``
(its assets under ``/console/``, its live feed ``GET /api/v1/console/stream`` as server-sent
events, ``GET /api/v1/console/stats``, ``GET /api/v1/console/form``, and ``GET
/api/v1/config/history/{revision}`` with the diff to the revision before it).

No request gets a 500: every error is a 4xx with an :class:`ErrorBody`, and OpenAPI lists
every status code each route returns.

Every write needs ``Authorization: Bearer <token>`` (401 without, 403 with a wrong one).
Changes are validated whole by the same pydantic models as the CLI and against the machine
envelope (422 names the field and the reason; nothing changes anywhere; the envelope itself
is read-only, ``GET /api/v1/envelope``), guarded by ETag / If-Match (412 when stale),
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
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import zenoh
from fastapi import Body, Depends, FastAPI, Header, HTTPException, Request
from fastapi import Path as FastApiPath
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel
from starlette.convertors import Convertor, register_url_convertor
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from atlas_cueing import keys
from atlas_cueing.atomic import atomic_write_text
from atlas_cueing.config import LIVE_SECTIONS, SECTIONS, PlatformConfig
from atlas_cueing.config_form import config_diff, form_fields
from atlas_cueing.config_store import ChangeRefusedError, ConfigStore
from atlas_cueing.jsonutil import finite_or_none
from atlas_cueing.kinematics import geometry_from_config, report

from .console import WEB_DIR, ConsoleFeed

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


def revision_messages(revision: int, old: PlatformConfig, new: PlatformConfig) -> dict[str, str]:
    """The config messages of a revision: one per changed section (JSON, keyed by section),
    each with the revision's whole ``config``: a stage takes the revision as one change, and
    one that missed or refused an earlier revision is brought to this one all the same."""
    o, n = old.model_dump(mode="json"), new.model_dump(mode="json")
    changed = [s for s in SECTIONS if o.get(s) != n.get(s)]
    return {s: json.dumps({"revision": revision, "section": s, "value": n[s], "config": n}) for s in changed}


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
        messages = revision_messages(revision, old, new)
        for s, msg in messages.items():
            self.session.put(keys.config(self.pid, s), msg, encoding=zenoh.Encoding.APPLICATION_JSON)
        return list(messages)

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
    """Refuse request bodies over ``limit`` bytes with 413, declared or streamed (chunked).

    The body is read here, up to the limit, before the app sees it (then replayed to it):
    an over-long stream is refused before any route runs, so no body parser can turn the
    refusal into a 400."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or len(declared) > 15 or int(declared) > self.limit):
            await self._refuse(send, 413 if declared.isdigit() else 400)
            return
        messages: list[Message] = []
        seen = 0
        while True:
            msg = await receive()
            messages.append(msg)
            if msg["type"] != "http.request":
                break  # http.disconnect: pass it on
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                await self._refuse(send, 413)
                return
            if not msg.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Send, status: int) -> None:
        detail = (f"request body larger than {self.limit} bytes" if status == 413
                  else "Content-Length is not a number of bytes")
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


class FieldProblem(BaseModel):
    field: str
    reason: str


class ErrorBody(BaseModel):
    """Every error response: a message, or (422) the fields refused and why."""

    detail: str | list[FieldProblem]


_WHY = {400: "an If-Match that is not a revision ETag, or a body that cannot be decoded (not UTF-8 JSON)",
        401: "no or malformed 'Authorization: Bearer <token>'",
        403: "wrong token", 404: "unknown section or revision", 412: "If-Match names a revision that is not current",
        413: "request body larger than api.max_body_bytes",
        422: "refused: the fields and the reasons (invalid, beyond the machine envelope, unfit to drive)"}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` of a route's error codes, each with :class:`ErrorBody`."""
    return {c: {"model": ErrorBody, "description": _WHY[c]} for c in codes}


def _field_problems(err: RequestValidationError) -> list[dict[str, str]]:
    out = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e.get("loc", ())) or "(request)"
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        ctx = e.get("ctx") or {}
        if e.get("type") == "json_invalid" and "error" in ctx:
            msg = f"{msg}: {ctx['error']}"
        out.append({"field": loc, "reason": msg})
    return out


_MAX_REVISION_DIGITS = 12
#: What an If-Match may be (documented in OpenAPI; anything else is 400).
IF_MATCH_PATTERN = r'^\s*(\*|(W/)?"?[0-9]{1,12}"?)\s*$'
class SectionConvertor(Convertor):
    """``{section:atlas_section}``: only a config section's name matches, so that
    ``PUT /api/v1/config/history`` is a 405, not a write to a section called "history"."""

    regex = "|".join(SECTIONS)

    def convert(self, value: str) -> str:
        return value

    def to_string(self, value: str) -> str:
        return value


register_url_convertor("atlas_section", SectionConvertor())
SECTION_PATH = "/api/v1/config/{section:atlas_section}"
Section = Annotated[str, FastApiPath(description="a config section; unknown: 404",
                                     json_schema_extra={"enum": list(SECTIONS)})]
IfMatch = Annotated[str, Header(description='the revision ETag the write is based on, e.g. "7"; 412 if stale',
                                       json_schema_extra={"pattern": IF_MATCH_PATTERN})]
#: Section bodies are JSON objects; which objects are a valid, drivable config in the machine
#: envelope is decided by the validators (422 with the fields and the reasons).
VALIDATE_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {"application/json": {"schema": {
    "oneOf": [{"type": "object", "required": ["section", "value"], "additionalProperties": False,
               "properties": {"section": {"type": "string", "enum": list(SECTIONS)}, "value": {"type": "object"},
                              "patch": {"type": "boolean"}}},
              {"type": "object", "required": ["config"], "additionalProperties": False,
               "properties": {"config": {"type": "object"}}}]}}}}}
OBJECT_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"type": "object", "description": "a section (PUT), a merge patch of one (PATCH) or a dry run"}}}}}
CONFIG_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"type": "object", "description": "a whole config (`config` of GET /api/v1/config)"}}}}}
#: The bearer token every write needs (an OpenAPI security scheme; refusals are ours: 401 / 403).
BEARER = HTTPBearer(auto_error=False, description="the API token (docs/api.md); every write needs it")


def parse_if_match(value: str | None) -> int | None:
    """The revision an If-Match names ("7", 7, W/"7"); None for absent or "*"."""
    if value is None or value.strip() == "*":
        return None
    v = value.strip().removeprefix("W/").strip('"')
    if not (v.isascii() and v.isdigit()) or len(v) > _MAX_REVISION_DIGITS:
        shown = value if len(value) <= 40 else value[:40] + "..."
        raise HTTPException(400, f"If-Match {shown!r} is not a revision ETag such as \"7\"")
    return int(v)


def etag(revision: int) -> dict[str, str]:
    return {"ETag": f'"{revision}"'}


def _estop_reason(body: bytes, content_type: str) -> str:
    """The reason of an e-stop request, if one can be read from whatever body it has:
    JSON ``{"reason": ...}``, a form ``reason=...``, else "operator"."""
    reason: Any = None
    text = body.decode("utf-8", "replace").strip()
    if text:
        try:
            data = json.loads(text)
        except (ValueError, RecursionError):  # a reason is optional: nothing stops the e-stop
            data = None
        if isinstance(data, dict):
            reason = data.get("reason")
        elif data is None and ("form" in content_type or "=" in text):
            from urllib.parse import parse_qs

            try:
                values = parse_qs(text, max_num_fields=20).get("reason")
                reason = values[0] if values else None
            except ValueError:
                reason = None
    if reason is None or isinstance(reason, dict | list):
        return "operator"
    text = "".join(ch for ch in str(reason)[:200] if ch.isprintable()).strip()  # one log line, no escapes
    return text or "operator"


ESTOP_BODY: dict[str, Any] = {
    "requestBody": {
        "required": False,
        "description": "Optional, and never a reason to refuse: any authorised POST engages the e-stop. "
                       "The reason is taken from JSON {\"reason\": \"...\"} or a form field reason=... when readable.",
        "content": {"application/json": {"schema": {}},
                    "application/x-www-form-urlencoded": {"schema": {"type": "object",
                                                                     "properties": {"reason": {"type": "string"}}}}},
    }
}


def create_app(store: ConfigStore, bus: Bus, token: str) -> FastAPI:
    app = FastAPI(title="atlas-cueing configuration API", version="1",
                  description="Live configuration of an Atlas motion platform (docs/api.md). Any request "
                              "with a body over api.max_body_bytes is refused with 413.",
                  responses=errors(413))

    def require_token(creds: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]) -> None:
        if creds is None or not creds.credentials.strip():
            raise HTTPException(401, "this write needs 'Authorization: Bearer <token>'",
                                headers={"WWW-Authenticate": "Bearer"})
        given = creds.credentials.strip().encode("utf-8", "surrogateescape")
        if not secrets.compare_digest(given, token.encode()):
            raise HTTPException(403, "wrong token")

    auth = [Depends(require_token)]

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, err: RequestValidationError) -> JSONResponse:
        # The same shape as every other 422 (ErrorBody); the input is never echoed (it may
        # hold NaN or megabytes).
        return JSONResponse({"detail": _field_problems(err)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, err: StarletteHTTPException) -> JSONResponse:
        headers = dict(err.headers or {})
        detail = err.detail
        if err.status_code == 404 and request.url.path.startswith("/api/v1/config/") and not any(
                r.matches(request.scope)[0] != Match.NONE for r in app.router.routes):
            section = request.url.path.removeprefix("/api/v1/config/")[:40]
            detail = f"unknown section {section!r}; sections are: {', '.join(SECTIONS)}"
        if err.status_code == 405:  # Allow: every method of every route of this path, not the first one's
            methods: set[str] = set()
            for route in app.router.routes:
                match, _ = route.matches(request.scope)
                if match != Match.NONE:
                    methods |= getattr(route, "methods", None) or set()
            headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse({"detail": detail}, status_code=err.status_code, headers=headers)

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

    def commit(change: Callable[[], int], section: str | None = None) -> JSONResponse:
        """A change of the store (it returns the new revision) under its lock: published and
        answered, or refused with nothing changed."""
        with store.lock:
            old = store.current
            try:
                n = change()
            except ChangeRefusedError as err:
                return refused(err)
            return change_response(n, section, old)

    envelope = store.envelope.model_dump(mode="json")

    @app.get("/healthz")
    def healthz() -> dict:
        return {"ok": True, "revision": store.revision, "estop": bus.estop["estop"]}

    @app.get("/api/v1/config")
    def get_config() -> JSONResponse:
        """The whole config and its revision; ``envelope``: the machine envelope (read-only)."""
        with store.lock:
            return JSONResponse({"revision": store.revision, "config": store.current.model_dump(mode="json"),
                                 "envelope": envelope}, headers=etag(store.revision))

    @app.put("/api/v1/config", dependencies=auth, responses=errors(400, 401, 403, 412, 413, 422),
             openapi_extra=CONFIG_BODY)
    def put_config(body: Annotated[Any, Body()],
                   if_match: IfMatch = None) -> JSONResponse:  # type: ignore[assignment]
        """Replace the whole config at once (the console's form): one revision, or nothing."""
        return commit(lambda: store.replace(body, parse_if_match(if_match)))

    @app.get("/api/v1/envelope")
    def get_envelope() -> dict:
        """The machine envelope every config is checked against; fixed at install, never writable here."""
        return envelope

    @app.get("/api/v1/config/history")
    def history() -> dict:
        return {"revision": store.revision, "history": store.history()}

    @app.post("/api/v1/config/validate", responses=errors(400, 404, 413, 422), openapi_extra=VALIDATE_BODY)
    def validate(body: Annotated[Any, Body()]) -> JSONResponse:
        """Dry run: ``{"section": s, "value": {...}, "patch": false}`` or ``{"config": {...}}``."""
        try:
            keys_ = set(body) if isinstance(body, dict) else set()
            if keys_ == {"config"}:
                cfg = store.candidate(body["config"])
            elif {"section", "value"} <= keys_ <= {"section", "value", "patch"} and isinstance(body["section"], str) \
                    and isinstance(body.get("patch", False), bool):
                cfg = store.propose(body["section"], body["value"], body.get("patch", False))
            else:
                raise ChangeRefusedError(422, [{"field": "(body)", "reason":
                                                "expected {'section', 'value'[, 'patch']} or {'config'}"}])
        except ChangeRefusedError as err:
            return refused(err)
        return JSONResponse({"valid": True, "revision": store.revision, "config": cfg.model_dump(mode="json")})

    @app.post("/api/v1/config/rollback/{revision}", dependencies=auth,
              responses=errors(400, 401, 403, 404, 412, 413, 422))
    def rollback(revision: int, if_match: IfMatch = None) -> JSONResponse:  # type: ignore[assignment]
        return commit(lambda: store.rollback(revision, parse_if_match(if_match)))

    @app.get(SECTION_PATH, responses=errors(404, 422))
    def get_section(section: Section) -> JSONResponse:
        if section not in SECTIONS:
            raise HTTPException(404, f"unknown section {section[:40]!r}; sections are: {', '.join(SECTIONS)}")
        with store.lock:
            return JSONResponse({"revision": store.revision, "section": section,
                                 "value": store.current.model_dump(mode="json")[section]},
                                headers=etag(store.revision))

    def write(section: str, body: Any, patch: bool, if_match: str | None) -> JSONResponse:
        return commit(lambda: store.apply(section, body, patch, parse_if_match(if_match)), section)

    write_errors = errors(400, 401, 403, 404, 412, 413, 422)

    @app.put(SECTION_PATH, dependencies=auth, responses=write_errors, openapi_extra=OBJECT_BODY)
    def put_section(section: Section, body: Annotated[Any, Body()],
                    if_match: IfMatch = None) -> JSONResponse:  # type: ignore[assignment]
        return write(section, body, False, if_match)

    @app.patch(SECTION_PATH, dependencies=auth, responses=write_errors, openapi_extra=OBJECT_BODY)
    def patch_section(section: Section, body: Annotated[Any, Body()],
                    if_match: IfMatch = None) -> JSONResponse:  # type: ignore[assignment]
        return write(section, body, True, if_match)

    @app.get("/api/v1/kinematics")
    def kinematics() -> JSONResponse:
        return JSONResponse(finite_or_none(report(geometry_from_config(store.current.geometry))))

    @app.get("/api/v1/status")
    def status() -> dict:
        return {"platform_id": store.current.platform_id, "revision": store.revision, "safety": bus.estop,
                "stages": finite_or_none(bus.stages())}

    @app.post("/api/v1/safety/estop", dependencies=auth, responses=errors(401, 403, 413), openapi_extra=ESTOP_BODY)
    async def estop(request: Request) -> dict:
        """Engage the e-stop. Whatever the body (none, JSON, a form, garbage), an authorised
        POST engages it; the reason is optional."""
        try:
            reason = _estop_reason(await request.body(), request.headers.get("content-type", ""))
        except Exception:  # nothing about the body may keep the e-stop from engaging
            reason = "operator"
        log.warning("E-STOP engaged over the API: %s", reason)
        return await run_in_threadpool(bus.set_estop, True, reason)

    @app.post("/api/v1/safety/release", dependencies=auth, responses=errors(401, 403, 413))
    def release() -> dict:
        log.warning("E-STOP released over the API")
        return bus.set_estop(False, "")

    @app.get("/api/v1/config/history/{revision}", responses=errors(404, 422))
    def revision(revision: int) -> JSONResponse:
        """Revision ``revision`` and ``diff``: what it changed from the revision before it."""
        try:
            data = store.revision_data(revision)
            try:
                before = store.revision_data(revision - 1)
            except ChangeRefusedError:
                before = None
        except ChangeRefusedError as err:
            return refused(err)
        return JSONResponse({"revision": revision, "config": data,
                             "diff": config_diff(before, data) if isinstance(before, dict) else None})

    # -- the operator console -----------------------------------------------------------------

    feed = ConsoleFeed(bus.session, bus.pid)
    app.state.console = feed
    schema = PlatformConfig.model_json_schema()

    @app.get("/api/v1/console/form")
    def console_form() -> JSONResponse:
        """The config form: one field per editable leaf of the config (dotted path, label with
        its unit, kind, bounds, current value), from the config model's JSON schema."""
        with store.lock:
            values, rev = store.current.model_dump(mode="json"), store.revision
        return JSONResponse({"revision": rev, "fields": finite_or_none(form_fields(schema, values, LIVE_SECTIONS))},
                            headers=etag(rev))

    @app.get("/api/v1/console/geometry")
    def console_geometry() -> JSONResponse:
        """What the 3D view draws: the sphere, the wheels' contact points and drive directions
        in W, and the limits the view and the plots show."""
        with store.lock:
            cfg = store.current
        geo = geometry_from_config(cfg.geometry)
        return JSONResponse(finite_or_none({
            "sphere_radius_m": geo.sphere_radius, "contacts_m": geo.R.tolist(), "drive": geo.u.tolist(),
            "wheel_radius_m": geo.r.tolist(), "max_wheel_speed_rad_s": cfg.drives.max_wheel_speed_rad_s,
            "position_limit_m": list(cfg.gantry.limits.position_m),
            "velocity_limit_m_s": list(cfg.gantry.limits.velocity_m_s)}))

    @app.get("/api/v1/console/stats")
    def console_stats() -> dict:
        """The console feed: frames made, and per browser frames sent and dropped."""
        return feed.stats()

    @app.get("/api/v1/console/stream", include_in_schema=False)
    async def console_stream() -> StreamingResponse:
        """Server-sent events: one telemetry frame (JSON) at most 60 times a second."""
        client = feed.connect()
        return StreamingResponse(feed.events(client), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html", headers={"Cache-Control": "no-store"})

    app.mount("/console", StaticFiles(directory=WEB_DIR), name="console")
    app.add_middleware(BodyLimit, limit=store.current.api.max_body_bytes)
    return app
