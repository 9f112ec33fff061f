"""The page's HTTP side (Starlette): the page itself, a server-sent event stream of everything the
hub learns, the newest pictures, past rounds, and the controls, which are forwarded to the
conductor, the arm and the camera over Zenoh.

Who may steer (``Access``): bound to loopback without a token, whoever reaches the page; with
``view.token`` set, whoever sends it (``Authorization: Bearer ...``); bound elsewhere without a
token, nobody (the page is read-only). A control from another origin is refused, and bound to
loopback the page answers only to loopback host names (no DNS rebinding).
"""
from __future__ import annotations

import asyncio
import hmac
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Awaitable, Callable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from services.core.cards import parse_cards
from services.core.config import CellConfig, Seed, ViewConfig
from services.core.errors import PokerError
from services.core.typed import Invalid, Range, build
from services.core.zservice import Client
from . import rounds
from .hub import Hub, Viewer

STATIC = Path(__file__).parent / "static"
STATIC_FILES = {"view.js": "text/javascript", "view.css": "text/css"}
PICTURES = ("camera", "annotated")
STATUS = {"bad_request": 400, "forbidden": 403, "not_found": 404, "not_ready": 409, "fault": 409,
          "unsupported_media_type": 415, "no_such_service": 503, "timeout": 504}
RETRY_MS = 1000  # how soon a page reconnects to a view that went away
KEEPALIVE_S = 15.0
CALL_TIMEOUT_S = 10.0
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")


class Forbidden(PokerError):
    code = "forbidden"


class UnsupportedMedia(PokerError):
    code = "unsupported_media_type"


@dataclass(frozen=True)
class StartBody:
    seed: Seed | None = None  # the twin deals a seeded random hand
    cards: tuple[str, ...] | None = None  # the twin deals these 13 cards

    def check(self) -> None:
        if self.seed is not None and self.cards is not None:
            raise ValueError("give 'seed' or 'cards', not both")
        if self.cards is not None:
            parse_cards(self.cards, count=13)


@dataclass(frozen=True)
class ConfirmBody:
    read: tuple[str, ...] | None = None  # a person's read: the 13 cards in slot order

    def check(self) -> None:
        if self.read is not None:
            parse_cards(self.read, count=13)


@dataclass(frozen=True)
class StreamBody:
    hz: Annotated[float, Range(0, 30)]


class Access:
    def __init__(self, settings: ViewConfig):
        self.settings = settings

    @property
    def summary(self) -> str:
        """Who may steer: "open" (loopback, no token), "token", or "read-only"."""
        if self.settings.token:
            return "token"
        return "open" if self.settings.loopback else "read-only"

    def check_host(self, request: Request) -> None:
        host = request.headers.get("host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if self.settings.loopback and name not in LOOPBACK_NAMES:
            raise Forbidden(f"host {host!r} is not this page's address: poker-view is bound to "
                            f"{self.settings.host}; open {self.settings.url}")

    def controls(self, request: Request) -> tuple[bool, str]:
        """Whether ``request`` may steer the cell, and if not, why."""
        token = self.settings.token
        if not token:
            if self.settings.loopback:
                return True, ""
            return False, (f"this page is read-only: poker-view is bound to {self.settings.host}, not loopback, "
                           "and view.token is not set")
        given = request.headers.get("authorization", "").removeprefix("Bearer ").strip()
        if not given:
            return False, f"the controls need the token (view.token): open the page as {self.settings.url}#token=..."
        if not hmac.compare_digest(given.encode(), token.encode()):
            return False, "the token is wrong (see view.token in the cell's config)"
        return True, ""

    def check_control(self, request: Request) -> None:
        own = f"{request.url.scheme}://{request.headers.get('host', '')}"
        origin = request.headers.get("origin")
        if (origin is not None and origin != own) or request.headers.get("sec-fetch-site") in ("cross-site", "same-site"):
            raise Forbidden(f"a control from {origin or 'another site'} is refused: controls are taken from "
                            f"this page's own origin ({own}) only")
        allowed, why = self.controls(request)
        if not allowed:
            raise Forbidden(why)


async def _body(request: Request, shape: type | None):
    """The request's JSON body built into ``shape`` (``None``: a command without fields)."""
    raw = await request.body()
    data = {}
    if raw.strip():
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            raise UnsupportedMedia("send the request body as JSON (Content-Type: application/json)")
        try:
            data = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Invalid("", f"request is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise Invalid("", f"request must be a JSON object, got {type(data).__name__}")
    if shape is None:
        if data:
            raise Invalid(sorted(data)[0], "unknown key (this command takes no fields)")
        return None
    return build(shape, data)


def _clean(body) -> dict:
    """A request body as the service takes it: no unset fields, cards in their canonical form."""
    out = {}
    for key, value in vars(body).items():
        if value is not None:
            out[key] = [str(c) for c in parse_cards(value)] if key in ("cards", "read") else value
    return out


# (HTTP path, service, verb, body shape)
COMMANDS = (("start", "conductor", "start", StartBody), ("pause", "conductor", "pause", None),
            ("resume", "conductor", "resume", None), ("abort", "conductor", "abort", None),
            ("confirm", "conductor", "confirm", ConfirmBody), ("clear_fault", "arm", "clear_fault", None),
            ("stream", "camera", "stream", StreamBody))


async def _stream(hub: Hub, viewer: Viewer, snapshot: str):
    try:
        yield f"retry: {RETRY_MS}\ndata: {snapshot}\n\n"
        while (batch := await viewer.next(KEEPALIVE_S)) is not None:
            yield "".join(f"data: {text}\n\n" for text in batch) if batch else ": keep-alive\n\n"
    finally:
        hub.leave(viewer)


def make_app(hub: Hub, client: Client, config: CellConfig) -> Starlette:
    access = Access(config.view)
    journal, out_dir = Path(config.conductor.journal), Path(config.conductor.out_dir)
    Endpoint = Callable[[Request], Awaitable[Response]]

    def guard(endpoint: Endpoint, control: bool = False) -> Endpoint:
        async def guarded(request: Request) -> Response:
            access.check_host(request)
            if control:
                access.check_control(request)
            return await endpoint(request)
        return guarded

    def command(service: str, verb: str, shape: type | None) -> Endpoint:
        async def forward(request: Request) -> Response:
            body = await _body(request, shape)
            payload = _clean(body) if body is not None else {}
            return JSONResponse(await run_in_threadpool(client.call, service, verb, payload, CALL_TIMEOUT_S))
        return forward

    async def page(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            raise rounds.NotFound(f"no static file {name!r} (there are {', '.join(STATIC_FILES)})")
        return FileResponse(STATIC / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-store"})

    async def events(request: Request) -> Response:
        viewer, snapshot = hub.join(asyncio.get_running_loop())
        return StreamingResponse(_stream(hub, viewer, snapshot), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    async def picture(request: Request) -> Response:
        source = request.path_params["source"]
        if source not in PICTURES:
            raise rounds.NotFound(f"no picture source {source!r} (there are {', '.join(PICTURES)})")
        latest = hub.picture(source)
        if latest is None:
            raise rounds.NotFound(f"no {source} picture yet")
        return Response(latest.data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    async def who(request: Request) -> Response:
        allowed, why = access.controls(request)
        return JSONResponse({"controls": allowed, "why": why, "bound": config.view.host, "table": config.table})

    async def snapshot(request: Request) -> Response:
        return Response(hub.snapshot(), media_type="application/json")

    async def past(request: Request) -> Response:
        return JSONResponse(await run_in_threadpool(rounds.list_rounds, journal))

    async def past_report(request: Request) -> Response:
        return JSONResponse(await run_in_threadpool(rounds.report, journal, out_dir, request.path_params["round"]))

    async def past_photo(request: Request) -> Response:
        return FileResponse(await run_in_threadpool(rounds.photo, journal, request.path_params["round"]),
                            media_type="image/jpeg")

    routes = [Route("/", guard(page)), Route("/static/{name}", guard(static)), Route("/events", guard(events)),
              Route("/pictures/{source}.jpg", guard(picture)), Route("/api/access", guard(who)),
              Route("/api/state", guard(snapshot)), Route("/api/rounds", guard(past)),
              Route("/api/rounds/{round:int}/round.json", guard(past_report)),
              Route("/api/rounds/{round:int}/photo.jpg", guard(past_photo))]
    routes += [Route(f"/api/{path}", guard(command(service, verb, shape), control=True), methods=["POST"])
               for path, service, verb, shape in COMMANDS]
    return Starlette(routes=routes, exception_handlers={PokerError: _error_reply, HTTPException: _http_error})


async def _error_reply(request: Request, exc: PokerError) -> Response:
    return JSONResponse(exc.to_wire(), status_code=STATUS.get(exc.code, 502))


async def _http_error(request: Request, exc: HTTPException) -> Response:
    if exc.status_code == 405:
        body = {"error": "method_not_allowed", "message": f"{request.method} {request.url.path}: use POST for controls, "
                                                          "GET for everything else"}
    else:
        body = {"error": "not_found" if exc.status_code == 404 else "http_error",
                "message": f"{request.method} {request.url.path}: {exc.detail}"}
    return JSONResponse(body, status_code=exc.status_code)
