"""The view service, ``poker-view``: the operator's page of the cell, an ordinary Zenoh client.

It subscribes to ``{prefix}/**/state``, ``{prefix}/conductor/event/phase``, ``{prefix}/camera/frame``,
``{prefix}/detector/annotated`` and the liveliness tokens ``{prefix}/@alive/*``, keeps the newest
of each in a ``Hub``, and serves the page over HTTP (uvicorn on a thread of its own). What the
page shows beyond the services' own state it works out on a worker thread: the read of the rack
with the detector's confidences (from the journal) and the paper's greedy split of the same
cards (from the strategy service). Services may come and go: a dead one shows as dead, and one
that comes back is asked for its state.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
from functools import partial
from pathlib import Path
from typing import Callable

import zenoh

from services.core.cli import run_service
from services.core.config import CellConfig
from services.core.errors import PokerError
from services.core.web import WebServer
from services.core.zservice import Client, Service
from . import rounds
from .app import Access, make_app
from .hub import Hub

READ_DONE = ("arranging", "confirming", "playing", "done")  # the conductor's phases after the read


class ViewService:
    def __init__(self, session: zenoh.Session, config: CellConfig):
        self.session = session
        self.prefix = config.prefix
        self.journal = Path(config.conductor.journal)
        self.log = logging.getLogger("poker.view")
        self.hub = Hub()
        self.client = Client(session, config.prefix)
        self.web = WebServer(make_app(self.hub, self.client, config), config.view.host, config.view.port,
                             "view.host, view.port")
        self._asked: dict[str, object] = {}  # what the worker was last asked to work out, by kind
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._worker = threading.Thread(target=self._work, name="view-worker", daemon=True)
        self._worker.start()
        p = config.prefix
        self._subscribers = [
            session.declare_subscriber(f"{p}/**/state", self._on_state),
            session.declare_subscriber(f"{p}/conductor/event/phase", self._on_phase),
            session.declare_subscriber(f"{p}/camera/frame", partial(self._on_picture, "camera")),
            session.declare_subscriber(f"{p}/detector/annotated", partial(self._on_picture, "annotated")),
            session.liveliness().declare_subscriber(f"{p}/@alive/*", self._on_alive, history=True)]
        self._jobs.put(partial(self._fetch, "*"))
        self.web.start()
        controls = Access(config.view).summary
        self.service = Service(session, p, "view", {"url": config.view.url, "controls": controls})
        self.log.info("the page is at %s (controls: %s)", config.view.url, controls)

    # --- Zenoh callbacks: short, never blocking -------------------------------------------------
    def _service_of(self, key: str) -> str:
        return key[len(self.prefix) + 1:].rsplit("/", 1)[0]

    def _json(self, sample: zenoh.Sample) -> dict | None:
        try:
            return json.loads(sample.payload.to_bytes())
        except (json.JSONDecodeError, UnicodeDecodeError):
            self.log.warning("%s: not JSON, left out", sample.key_expr)
            return None

    def _on_state(self, sample: zenoh.Sample) -> None:
        service, state = self._service_of(str(sample.key_expr)), self._json(sample)
        if state is None:
            return
        self.hub.set_state(service, state)
        if service == "conductor":
            self._follow(state)

    def _on_phase(self, sample: zenoh.Sample) -> None:
        event = self._json(sample)
        if event is not None:
            self.hub.add_phase(event)

    def _on_picture(self, source: str, sample: zenoh.Sample) -> None:
        meta = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
        self.hub.set_picture(source, sample.payload.to_bytes(), meta)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        self.hub.set_alive(service, alive)
        if alive:
            self._jobs.put(partial(self._fetch, service))
        if alive and service == "strategy":
            self._asked.pop("greedy", None)  # the greedy split may have failed while it was away
            self._follow(self.hub.state("conductor") or {})

    def _follow(self, state: dict) -> None:
        """Ask the worker for what the conductor's new state calls for (once per round and hand)."""
        round_id, arrangement = state.get("round"), state.get("arrangement")
        if round_id is not None and (arrangement or state.get("phase") in READ_DONE) and self._asked.get("read") != round_id:
            self._asked["read"] = round_id
            self._jobs.put(partial(self._read, round_id, state))
        if arrangement:
            key = (round_id, tuple(sorted(arrangement["slots"])))
            if self._asked.get("greedy") != key:
                self._asked["greedy"] = key
                self._jobs.put(partial(self._greedy, round_id, arrangement))

    # --- the worker -------------------------------------------------------------------------------
    def _work(self) -> None:
        for job in iter(self._jobs.get, None):
            try:
                job()
            except Exception:  # the page must go on showing the cell whatever one job did
                self.log.exception("view job failed")

    def _fetch(self, service: str) -> None:
        for reply in self.session.get(f"{self.prefix}/{service}/state", timeout=2.0):
            if reply.ok is not None:
                self._on_state(reply.ok)

    def _read(self, round_id: int, state: dict) -> None:
        try:
            read = rounds.read_of(self.journal, round_id)
        except rounds.NotFound:
            read = None
        if read is None:  # no journal here: the conductor's cards, without confidences
            read = {"round": round_id, "manual": None, "photo": None,
                    "slots": [{"slot": s, "card": e["card"], "confidence": None} for s, e in enumerate(state.get("cards") or [])]}
        self.hub.set_derived("read", read)

    def _greedy(self, round_id: int, arrangement: dict) -> None:
        cards = arrangement["front"] + arrangement["middle"] + arrangement["back"]
        try:
            split = self.client.call("strategy", "arrange", {"cards": cards, "slots": arrangement["slots"],
                                                             "strategy": "greedy"}, timeout=10.0)
            self.hub.set_derived("greedy", {"round": round_id, "arrangement": split})
        except PokerError as exc:
            self._asked.pop("greedy", None)
            self.hub.set_derived("greedy", {"round": round_id, "error": str(exc)})

    def close(self) -> None:
        self.hub.close()
        self.web.stop()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._jobs.put(None)
        self._worker.join(timeout=5)
        self.service.close()


def main(argv=None) -> int:
    return run_service("poker-view", "the operator's web page of the cell", ViewService, argv)
