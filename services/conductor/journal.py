"""The round journal in SQLite: every step is written before it is reported done, together with
the whereabouts of every card, so a conductor that is killed picks the round up where it stopped.

A step is first written ``started`` (before its command is sent) and then ``done`` (after its
reply). On restart, a step found ``started`` is sent again with the same operation id, and the
arm's own record settles it (services/arm/ops.py): a finished op is answered without moving, an op
cut in the middle is refused as ``interrupted`` and settled by the twin's world or by a person
(round.py), never by guessing.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

from services.core.store import open_store

SCHEMA = """
CREATE TABLE IF NOT EXISTS rounds (
    id INTEGER PRIMARY KEY, created REAL NOT NULL, status TEXT NOT NULL,
    request TEXT NOT NULL, facts TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS steps (
    round_id INTEGER NOT NULL REFERENCES rounds(id), name TEXT NOT NULL, status TEXT NOT NULL,
    detail TEXT NOT NULL DEFAULT '{}', cards TEXT NOT NULL DEFAULT '[]', at REAL NOT NULL,
    PRIMARY KEY (round_id, name)
);
"""


class Journal:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self.db = open_store(self.path, SCHEMA)

    def _write(self, sql: str, args: tuple) -> sqlite3.Cursor:
        with self._lock:
            return self.db.execute(sql, args)

    def new_round(self, request: dict) -> int:
        return self._write("INSERT INTO rounds (created, status, request) VALUES (?, 'running', ?)",
                           (time.time(), json.dumps(request))).lastrowid

    def unfinished_round(self) -> int | None:
        row = self.db.execute("SELECT id FROM rounds WHERE status NOT IN ('done', 'aborted') ORDER BY id DESC LIMIT 1").fetchone()
        return row[0] if row else None

    def round(self, round_id: int) -> dict:
        created, status, request, facts = self.db.execute(
            "SELECT created, status, request, facts FROM rounds WHERE id = ?", (round_id,)).fetchone()
        return {"id": round_id, "created": created, "status": status, "request": json.loads(request),
                "facts": json.loads(facts)}

    def set_status(self, round_id: int, status: str) -> None:
        self._write("UPDATE rounds SET status = ? WHERE id = ?", (status, round_id))

    def set_fact(self, round_id: int, key: str, value) -> None:
        with self._lock:
            facts = json.loads(self.db.execute("SELECT facts FROM rounds WHERE id = ?", (round_id,)).fetchone()[0])
            facts[key] = value
            self.db.execute("UPDATE rounds SET facts = ? WHERE id = ?", (json.dumps(facts), round_id))

    def start_step(self, round_id: int, name: str, detail: dict) -> None:
        self._write("INSERT OR REPLACE INTO steps (round_id, name, status, detail, at) VALUES (?, ?, 'started', ?, ?)",
                    (round_id, name, json.dumps(detail), time.time()))

    def finish_step(self, round_id: int, name: str, detail: dict, cards: list[dict]) -> None:
        self._write("UPDATE steps SET status = 'done', detail = ?, cards = ?, at = ? WHERE round_id = ? AND name = ?",
                    (json.dumps(detail), json.dumps(cards), time.time(), round_id, name))

    def step(self, round_id: int, name: str) -> dict | None:
        row = self.db.execute("SELECT status, detail, cards FROM steps WHERE round_id = ? AND name = ?",
                              (round_id, name)).fetchone()
        return None if row is None else {"status": row[0], "detail": json.loads(row[1]), "cards": json.loads(row[2])}

    def last_cards(self, round_id: int) -> list[dict] | None:
        row = self.db.execute("SELECT cards FROM steps WHERE round_id = ? AND status = 'done' ORDER BY at DESC LIMIT 1",
                              (round_id,)).fetchone()
        return json.loads(row[0]) if row else None

    def close(self) -> None:
        self.db.close()
