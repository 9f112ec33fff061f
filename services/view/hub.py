"""What the page shows, kept up to date from Zenoh's threads and pushed to every open page.

The hub holds the last state of every service, their liveliness, the phase events of the
current round, the newest JPEG of each picture source and what the view worked out itself (the
read with its confidences, the greedy split). Each open page has a ``Viewer``: a small outbox
on the web server's event loop where a newer message replaces an older one of the same key (a
page that falls behind gets the newest arm state, not a backlog), while phase events, each with
a key of its own, all arrive and in order.
"""
from __future__ import annotations

import asyncio
import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any


def dumps(message: dict) -> str:
    return json.dumps(message, separators=(",", ":"))


class Viewer:
    """One open page's outbox; lives on the event loop, fed through ``call_soon_threadsafe``."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self._pending: OrderedDict[str, str] = OrderedDict()
        self._ready = asyncio.Event()
        self.closed = False

    def put(self, key: str, text: str) -> None:
        self._pending.pop(key, None)
        self._pending[key] = text
        self._ready.set()

    def close(self) -> None:
        self.closed = True
        self._ready.set()

    async def next(self, timeout: float) -> list[str] | None:
        """The messages waiting (``[]`` after ``timeout`` seconds of quiet), ``None`` once closed."""
        try:
            await asyncio.wait_for(self._ready.wait(), timeout)
        except asyncio.TimeoutError:
            return []
        self._ready.clear()
        if self.closed:
            return None
        items = list(self._pending.values())
        self._pending.clear()
        return items


@dataclass
class Picture:
    data: bytes
    n: int
    meta: dict


class Hub:
    def __init__(self):
        self._lock = threading.Lock()
        self._states: dict[str, dict] = {}
        self._alive: dict[str, bool] = {}
        self._phases: list[dict] = []
        self._pictures: dict[str, Picture] = {}
        self._derived: dict[str, Any] = {}
        self._viewers: set[Viewer] = set()
        self._seq = 0
        self._closed = False

    # --- written from Zenoh's and the view's worker threads ----------------------------------
    def set_state(self, service: str, state: dict) -> None:
        with self._lock:
            self._states[service] = state
            self._push(f"state/{service}", {"type": "state", "service": service, "state": state})

    def set_alive(self, service: str, alive: bool) -> None:
        with self._lock:
            self._alive[service] = alive
            self._push(f"alive/{service}", {"type": "alive", "service": service, "alive": alive})

    def add_phase(self, event: dict) -> None:
        with self._lock:
            if self._phases and self._phases[-1].get("round") != event.get("round"):
                self._phases = []  # a new round: a new timeline
            self._phases.append(event)
            self._seq += 1
            self._push(f"phase/{self._seq}", {"type": "phase", "event": event})

    def set_picture(self, source: str, data: bytes, meta: dict) -> None:
        with self._lock:
            n = self._pictures[source].n + 1 if source in self._pictures else 1
            self._pictures[source] = Picture(data, n, meta)
            self._push(f"picture/{source}", {"type": "picture", "source": source, "n": n, "meta": meta})

    def set_derived(self, name: str, value: Any) -> None:
        """Something the view worked out itself: ``read`` (cards and confidences), ``greedy``."""
        with self._lock:
            self._derived[name] = value
            self._push(f"derived/{name}", {"type": "derived", "name": name, "value": value})

    def _push(self, key: str, message: dict) -> None:
        text = dumps(message)
        for viewer in self._viewers:
            viewer.loop.call_soon_threadsafe(viewer.put, key, text)

    # --- read by the web app ------------------------------------------------------------------
    def state(self, service: str) -> dict | None:
        with self._lock:
            return self._states.get(service)

    def picture(self, source: str) -> Picture | None:
        with self._lock:
            return self._pictures.get(source)

    def snapshot(self) -> str:
        with self._lock:
            return dumps(self._snapshot())

    def _snapshot(self) -> dict:
        return {"type": "snapshot", "states": self._states, "alive": self._alive, "phases": self._phases,
                "pictures": {k: {"n": p.n, "meta": p.meta} for k, p in self._pictures.items()},
                "derived": self._derived}

    def join(self, loop: asyncio.AbstractEventLoop) -> tuple[Viewer, str]:
        """A new page's outbox and the snapshot it starts from, taken together: nothing that
        happens after the snapshot is missed, nothing before it arrives twice."""
        viewer = Viewer(loop)
        with self._lock:
            if self._closed:
                viewer.close()  # the view is stopping: the snapshot, then the end of the stream
            else:
                self._viewers.add(viewer)
            return viewer, dumps(self._snapshot())

    def leave(self, viewer: Viewer) -> None:
        with self._lock:
            self._viewers.discard(viewer)

    def close(self) -> None:
        """End every page's stream (the pages reconnect by themselves to the next view)."""
        with self._lock:
            viewers, self._viewers, self._closed = self._viewers, set(), True
        for viewer in viewers:
            if not viewer.loop.is_closed():
                viewer.loop.call_soon_threadsafe(viewer.close)
