"""The Zenoh face every service shares: session, state, commands, events, liveliness, calls.

Key expressions (DESIGN.md): ``{prefix}/{service}/state`` (queryable + published on change),
``{prefix}/{service}/event/{name}``, ``{prefix}/{service}/@cmd/{verb}`` (JSON in, JSON out, or
an error reply ``{"error", "message"}``), ``{prefix}/@alive/{service}`` (liveliness token).
"""
from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import zenoh

from .config import ZenohConfig
from .errors import NoSuchService, NotReady, PokerError, RemoteError, Timeout, UnknownCommand
from .typed import Invalid, build

JSON = zenoh.Encoding.APPLICATION_JSON


def zenoh_config(settings: ZenohConfig, sections: dict[str, str] | None = None) -> zenoh.Config:
    """A Zenoh config from the cell's settings: its JSON5 file, or the inline values; ``sections``
    adds whole sections as JSON5 text (the router's ``access_control``)."""
    if settings.config_file:
        return zenoh.Config.from_file(settings.config_file)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode.value))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(round(settings.lease_s * 1000)))
    if settings.tls:
        tls = settings.tls
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": tls.ca, "enable_mtls": True, "verify_name_on_connect": True,
            "listen_certificate": tls.certificate, "listen_private_key": tls.key,
            "connect_certificate": tls.certificate, "connect_private_key": tls.key}))
    for key, text in (sections or {}).items():
        conf.insert_json5(key, text)
    return conf


def open_session(settings: ZenohConfig, sections: dict[str, str] | None = None) -> zenoh.Session:
    return zenoh.open(zenoh_config(settings, sections))


@dataclass(frozen=True)
class Binary:
    """A non-JSON payload (a JPEG) with its encoding and an optional JSON attachment."""

    data: bytes
    encoding: str = "image/jpeg"
    meta: dict | None = None


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def _snapshot(obj: dict) -> dict:
    """A deep copy that shares nothing with ``obj`` (and proves it is JSON)."""
    return json.loads(_dumps(obj))


def _error_wire(exc: BaseException) -> dict:
    if isinstance(exc, PokerError):
        return exc.to_wire()
    return {"error": "internal", "message": f"{type(exc).__name__}: {exc}"}


class Service:
    """One service's Zenoh face on a session. Handlers know nothing of Zenoh.

    A command handler takes the validated request (a dataclass, or ``Binary`` for commands that
    take raw payloads, or nothing) and returns a JSON-able value or a ``Binary``; a raised
    ``PokerError`` becomes an error reply with its code, any other exception an ``internal``
    error reply that is logged. Each verb has its own worker thread, so a long command never
    blocks state queries or other verbs. A verb the service lacks gets ``unknown_command``,
    naming the verbs it has.
    """

    def __init__(self, session: zenoh.Session, prefix: str, name: str, state: dict | None = None):
        """``state`` is the state the service shows from its first moment: it is in place before
        the state queryable and the liveliness token exist, so no caller ever reads ``{}``."""
        self.session = session
        self.prefix = prefix
        self.name = name
        self.log = logging.getLogger(f"poker.{name}")
        self._lock = threading.Lock()
        self._publishing = threading.Lock()
        self._state: dict = _snapshot(state or {})
        self._closed = False
        self._entities: list = []
        self._workers: list[threading.Thread] = []
        self._state_key = f"{prefix}/{name}/state"
        self._verbs: list[str] = []
        self._entities.append(session.declare_queryable(self._state_key, self._answer_state))
        self._entities.append(session.declare_queryable(f"{prefix}/{name}/@cmd/*", self._answer_unknown))
        self._token = session.liveliness().declare_token(f"{prefix}/@alive/{name}")

    # --- state and events -------------------------------------------------------------
    @property
    def state(self) -> dict:
        with self._lock:
            return json.loads(json.dumps(self._state))

    def update_state(self, **changes: Any) -> None:
        """Merge ``changes`` into the state; publish the whole state if anything changed.

        The changes are copied first, so the caller may go on mutating its own objects while
        state queries are answered; the put happens inside the publishing lock, so subscribers
        receive the states in the order they were made."""
        changes = _snapshot(changes)
        with self._publishing:
            with self._lock:
                new = {**self._state, **changes}
                if new == self._state:
                    return
                self._state = new
            if not self._closed:
                self.session.put(self._state_key, _dumps(new), encoding=JSON)

    def _answer_state(self, query: zenoh.Query) -> None:
        with query:
            with self._lock:
                payload = _dumps(self._state)
            query.reply(self._state_key, payload, encoding=JSON)

    def _answer_unknown(self, query: zenoh.Query) -> None:
        """Every command query passes here too: a verb that is served is left to its own queryable;
        any other gets an error reply naming the verbs there are."""
        with query:
            verb = str(query.key_expr).rsplit("/", 1)[-1]
            if verb in self._verbs:
                return
            if self._verbs:
                error = UnknownCommand(f"{self.name} has no command {verb[:40]!r}; its commands: "
                                       f"{', '.join(sorted(self._verbs))}")
            else:  # alive but still starting (a restarted service): a caller waits, as for one not there
                error = NotReady(f"{self.name} is starting: it serves no command yet")
            query.reply_err(_dumps(error.to_wire()), encoding=JSON)

    def event(self, name: str, body: dict) -> None:
        if not self._closed:
            self.session.put(f"{self.prefix}/{self.name}/event/{name}", _dumps(body), encoding=JSON)

    def publish(self, suffix: str, item: Binary, block: bool = False) -> None:
        """Put ``item`` on ``{prefix}/{name}/{suffix}``. A stream's item may be dropped when the
        network is congested (the next one follows); ``block=True`` waits instead, for an item
        that comes once and must not be lost (a photo the robot posted)."""
        if not self._closed:
            self.session.put(f"{self.prefix}/{self.name}/{suffix}", item.data, encoding=item.encoding,
                             attachment=_dumps(item.meta) if item.meta is not None else None,
                             congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP)

    # --- commands -----------------------------------------------------------------------
    def command(self, verb: str, handler: Callable, request: type | None = None,
                binary: bool = False) -> None:
        """Serve ``{prefix}/{name}/@cmd/{verb}``. ``request`` is the dataclass of the JSON body
        (``None``: an empty body or ``{}``); ``binary=True`` hands the raw payload over."""
        key = f"{self.prefix}/{self.name}/@cmd/{verb}"
        queryable = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
        self._entities.append(queryable)
        self._verbs.append(verb)
        worker = threading.Thread(target=self._serve, args=(queryable, verb, handler, request, binary),
                                  name=f"{self.name}-{verb}", daemon=True)
        worker.start()
        self._workers.append(worker)

    def _serve(self, queryable, verb, handler, request, binary) -> None:
        for query in queryable:
            with query:
                self._answer(query, verb, handler, request, binary)

    def _answer(self, query, verb, handler, request, binary) -> None:
        try:
            result = handler(*self._arguments(query, request, binary))
        except Exception as exc:  # a handler never kills the service
            if not isinstance(exc, PokerError):
                self.log.exception("command %s failed", verb)
            else:
                self.log.info("command %s refused: %s", verb, exc)
            query.reply_err(_dumps(_error_wire(exc)), encoding=JSON)
            return
        if isinstance(result, Binary):
            query.reply(query.key_expr, result.data, encoding=result.encoding,
                        attachment=_dumps(result.meta) if result.meta is not None else None)
        else:
            query.reply(query.key_expr, _dumps(result), encoding=JSON)

    @staticmethod
    def _arguments(query, request, binary) -> tuple:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        if binary:
            return (Binary(raw, str(query.encoding)),)
        try:
            body = json.loads(raw) if raw.strip() else {}
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Invalid("", f"request is not valid JSON: {exc}") from None
        except RecursionError:
            raise Invalid("", "request nests too deep to be read") from None
        if not isinstance(body, dict):
            raise Invalid("", f"request must be a JSON object, got {type(body).__name__}")
        if request is None:
            if body:
                raise Invalid(sorted(body)[0], "unknown key (this command takes no fields)")
            return ()
        return (build(request, body),)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._token.undeclare()
        for entity in self._entities:
            entity.undeclare()
        for worker in self._workers:
            worker.join(timeout=1.0)



class Client:
    """Calls other services' commands and reads their state.

    ``call`` returns the reply (a dict, or ``Binary``) or raises: ``NoSuchService`` (nothing
    answered: every service answers even a verb it lacks, with ``unknown_command``), ``Timeout``,
    or ``RemoteError`` carrying the error reply's code.
    """

    def __init__(self, session: zenoh.Session, prefix: str):
        self.session = session
        self.prefix = prefix

    def alive(self, service: str, timeout: float = 1.0) -> bool:
        replies = self.session.liveliness().get(f"{self.prefix}/@alive/{service}", timeout=timeout)
        return any(reply.ok is not None for reply in replies)

    def call(self, service: str, verb: str, request: dict | Binary | None = None,
             timeout: float = 5.0) -> Any:
        key = f"{self.prefix}/{service}/@cmd/{verb}"
        if isinstance(request, Binary):
            payload, encoding = request.data, request.encoding
        else:
            payload, encoding = _dumps(request or {}), JSON
        replies = list(self.session.get(key, payload=payload, encoding=encoding, timeout=timeout))
        if not replies:  # a service answers even a verb it lacks: it is gone, or going
            alive = "" if self.alive(service) else ", no liveliness token"
            raise NoSuchService(f"no service {service!r} on {self.prefix} answered {verb!r} (no reply{alive})")
        return self._decode(replies[0], key, timeout)

    def state(self, service: str, timeout: float = 2.0) -> dict:
        key = f"{self.prefix}/{service}/state"
        replies = list(self.session.get(key, timeout=timeout))
        if not replies:
            raise NoSuchService(f"no service {service!r} on {self.prefix} (no state queryable)")
        return self._decode(replies[0], key, timeout)

    @staticmethod
    def _decode(reply: zenoh.Reply, key: str, timeout: float) -> Any:
        if reply.ok is not None:
            sample = reply.ok
            data = sample.payload.to_bytes()
            encoding = str(sample.encoding)
            if encoding.startswith("application/json"):
                return json.loads(data)
            meta = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else None
            return Binary(data, encoding, meta)
        raw = reply.err.payload.to_bytes()
        try:
            body = json.loads(raw)
            return_code, message = body["error"], body.get("message", "")
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            if raw.strip() == b"Timeout":
                raise Timeout(f"{key}: no reply within {timeout:g} s") from None
            raise RemoteError("internal", f"{key}: unreadable error reply {raw[:200]!r}") from None
        raise RemoteError(return_code, message)


def wait_until(predicate: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` seconds pass; return its last value."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)
