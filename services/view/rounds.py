"""Past rounds, read from the conductor's SQLite journal (opened read-only: the view never writes
it) and from its run folder. A view on another machine than the conductor has no journal and
says so."""
from __future__ import annotations

import json
import sqlite3
from contextlib import closing
from pathlib import Path
from urllib.parse import quote

from services.core.errors import PokerError


class NotFound(PokerError):
    code = "not_found"


def _open(journal: Path) -> sqlite3.Connection:
    if not journal.exists():
        raise NotFound(f"no journal at {journal} (the conductor's conductor.journal; a view on another "
                       "machine than the conductor has none)")
    return sqlite3.connect(f"file:{quote(str(journal.resolve()))}?mode=ro", uri=True)


def _summary(row: tuple) -> dict:
    round_id, created, status, request, facts = row
    facts = json.loads(facts)
    arrangement = facts.get("arrangement") or {}
    return {"id": round_id, "created": created, "status": status, "request": json.loads(request),
            "expected_points": arrangement.get("expected_points"), "strategy": arrangement.get("strategy"),
            "categories": arrangement.get("categories")}


def list_rounds(journal: Path, limit: int = 50) -> list[dict]:
    """The newest ``limit`` rounds, newest first."""
    with closing(_open(journal)) as db:
        rows = db.execute("SELECT id, created, status, request, facts FROM rounds ORDER BY id DESC LIMIT ?",
                          (limit,)).fetchall()
    return [_summary(row) for row in rows]


def _facts(db: sqlite3.Connection, round_id: int) -> tuple[str, dict]:
    row = db.execute("SELECT status, facts FROM rounds WHERE id = ?", (round_id,)).fetchone()
    if row is None:
        raise NotFound(f"no round {round_id} in the journal")
    return row[0], json.loads(row[1])


def _read_detail(db: sqlite3.Connection, round_id: int) -> dict | None:
    row = db.execute("SELECT detail FROM steps WHERE round_id = ? AND name = 'read' AND status = 'done'",
                     (round_id,)).fetchone()
    return json.loads(row[0]) if row else None


def report(journal: Path, out_dir: Path, round_id: int) -> dict:
    """Round ``round_id``'s round.json: the conductor's own file while it is this round's, else the
    same facts from the journal (marked ``"from": "journal"``)."""
    written = out_dir / "round.json"
    if written.exists():
        data = json.loads(written.read_text())
        if data.get("round") == round_id:
            return data
    with closing(_open(journal)) as db:
        status, facts = _facts(db, round_id)
        row = db.execute("SELECT cards FROM steps WHERE round_id = ? AND status = 'done' ORDER BY at DESC LIMIT 1",
                         (round_id,)).fetchone()
    cards = json.loads(row[0]) if row else []
    final = {e["card"]: {k: v for k, v in e.items() if k != "card" and v is not None} for e in cards if e.get("card")}
    return {"round": round_id, "status": status, "deal": facts.get("deal"), "read": facts.get("read"),
            "arrangement": facts.get("arrangement"), "final": final, "timings": facts.get("timings", {}),
            "from": "journal"}


def read_of(journal: Path, round_id: int) -> dict | None:
    """How round ``round_id``'s rack was read: each slot's card and the detector's confidence
    (``None`` where a person gave the cards), and the annotated photo; ``None`` before the read."""
    with closing(_open(journal)) as db:
        _facts(db, round_id)
        detail = _read_detail(db, round_id)
    if detail is None:
        return None
    confidence = {c["slot"]: c["confidence"] for c in detail.get("cards") or []}
    return {"round": round_id, "manual": detail.get("cards") is None, "photo": detail.get("annotated"),
            "slots": [{"slot": s, "card": detail["read"][str(s)], "confidence": confidence.get(s)} for s in range(13)]}


def photo(journal: Path, round_id: int) -> Path:
    """The annotated photo the round's cards were read from."""
    read = read_of(journal, round_id)
    where = read and read["photo"]
    if not where or not Path(where).exists():
        why = ("its cards are not read yet" if read is None else "a person gave its cards" if read["manual"]
               else f"{where} is not on this machine")
        raise NotFound(f"round {round_id} has no photo ({why})")
    return Path(where)
