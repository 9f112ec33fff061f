"""The arm's record of its operations, in SQLite: an op is written ``started`` before its first
motion and ``done`` with its reply after its last, so an arm process that is killed and started
again knows which ops finished (it answers them again without moving) and which were cut in the
middle (it refuses to run them again: where their card is now, it cannot know)."""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from services.core.config import CellConfig
from services.core.store import open_store

KEPT = 2000  # the newest ops kept; older ones belong to rounds long finished

SCHEMA = """
CREATE TABLE IF NOT EXISTS ops (
    op TEXT PRIMARY KEY, activity TEXT NOT NULL, status TEXT NOT NULL, reply TEXT, at REAL NOT NULL
);
"""


def ops_path(config: CellConfig) -> Path:
    """``arm.ops``, or beside the conductor's journal."""
    return Path(config.arm.ops or f"{config.conductor.journal}.arm-ops")


class OpsRecord:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self.db = open_store(self.path, SCHEMA)

    def get(self, op: str) -> dict | None:
        """``{"activity", "status", "reply"}`` of ``op``, or None when it was never started."""
        with self._lock:
            row = self.db.execute("SELECT activity, status, reply FROM ops WHERE op = ?", (op,)).fetchone()
        if row is None:
            return None
        return {"activity": row[0], "status": row[1], "reply": json.loads(row[2]) if row[2] else None}

    def start(self, op: str, activity: str) -> None:
        with self._lock:
            self.db.execute("INSERT OR REPLACE INTO ops (op, activity, status, at) VALUES (?, ?, 'started', ?)",
                            (op, activity, time.time()))

    def finish(self, op: str, reply: dict) -> None:
        with self._lock:
            self.db.execute("UPDATE ops SET status = 'done', reply = ?, at = ? WHERE op = ?",
                            (json.dumps(reply), time.time(), op))
            self.db.execute("DELETE FROM ops WHERE at < (SELECT at FROM ops ORDER BY at DESC LIMIT 1 OFFSET ?)",
                            (KEPT,))

    def forget(self, op: str) -> None:
        """An op that failed in this process, at a step it knows: asking again runs it again."""
        with self._lock:
            self.db.execute("DELETE FROM ops WHERE op = ? AND status = 'started'", (op,))

    def recent(self, n: int = 8) -> list[str]:
        with self._lock:
            rows = self.db.execute("SELECT op FROM ops WHERE status = 'done' ORDER BY at DESC LIMIT ?", (n,)).fetchall()
        return [r[0] for r in reversed(rows)]

    def close(self) -> None:
        self.db.close()
