"""The conductor service: ``{prefix}/conductor/@cmd/{start,pause,resume,abort,confirm}``,
``{prefix}/conductor/state`` and ``{prefix}/conductor/event/phase``. An unfinished round found
in the journal at start is continued."""
from __future__ import annotations

import json
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from services.core.cards import parse_cards
from services.core.cli import run_service
from services.core.config import CellConfig
from services.core.errors import NotReady
from services.core.zservice import Client, Service
from .cell import ZenohCell
from .journal import Journal
from .round import Round, bookkept_places, placement_check


ENDED = ("done", "aborted", "failed")


@dataclass(frozen=True)
class StartRequest:
    seed: int | None = None  # the twin deals a seeded random hand
    cards: tuple[str, ...] | None = None  # the twin deals these cards


@dataclass(frozen=True)
class ConfirmRequest:
    read: tuple[str, ...] | None = None  # the 13 cards in slot order, when a person read them


class ConductorService:
    def __init__(self, session: zenoh.Session, config: CellConfig, out_dir: str | None = None):
        self.config = config
        self.out_dir = Path(out_dir or config.conductor.out_dir)
        self.journal = Journal(config.conductor.journal)
        self.service = Service(session, config.prefix, "conductor", {"phase": "idle", "round": None})
        self.cell = ZenohCell(Client(session, config.prefix), self.service, self.out_dir, config)
        self.round: Round | None = None
        self._thread: threading.Thread | None = None
        self._last_phase = None
        unfinished = self.journal.unfinished_round()
        if unfinished is not None:
            self.service.log.info("continuing round %s from the journal", unfinished)
            self._launch(unfinished)
        # only now: a start that came before the journal's round runs would begin a second one
        for verb, handler, request in (("start", self.start, StartRequest), ("pause", self.pause, None),
                                       ("resume", self.resume, None), ("abort", self.abort, None),
                                       ("confirm", self.confirm, ConfirmRequest)):
            self.service.command(verb, handler, request)

    def _notify(self, state: dict) -> None:
        self.service.update_state(**state)
        if state["phase"] != self._last_phase:
            self._last_phase = state["phase"]
            self.service.event("phase", {"phase": state["phase"], "round": state["round"], "step": state["step"],
                                         "reason": (state.get("hold") or {}).get("reason"), "time": time.time()})

    def _launch(self, round_id: int) -> None:
        self.round = Round(self.cell, self.journal, self.config.conductor, self._notify)
        self._thread = threading.Thread(target=self._run, args=(round_id,), name="round", daemon=True)
        self._thread.start()

    def _run(self, round_id: int) -> None:
        try:
            state = self.round.run(round_id)
            if state["phase"] == "done":
                self._write_report(round_id)
        except Exception as exc:  # the round must never die silently
            self.service.log.exception("round %s stopped", round_id)
            self._notify({**self.round.state, "phase": "failed", "last_error": f"{type(exc).__name__}: {exc}"})

    def _write_report(self, round_id: int) -> None:
        facts = self.journal.round(round_id)["facts"]
        if facts.get("deal"):  # the twin dealt, so the twin's world says where the cards are
            final, against = self.cell.world()["cards"], "twin"
        else:
            final, against = bookkept_places(self.round.state["cards"]), "bookkeeping"
        check = placement_check(facts["arrangement"], final, against, facts.get("final_photo"),
                                self.config.detector.accept_confidence)
        report = {"round": round_id, "deal": facts.get("deal"), "read": facts.get("read"),
                  "arrangement": facts["arrangement"], "final": final, "timings": facts.get("timings", {}),
                  "holds": facts.get("holds", []),
                  "every_card_placed": check["every_card_placed"], "placement_check": check}
        self.out_dir.mkdir(parents=True, exist_ok=True)
        staged = self.out_dir / "round.json.tmp"
        staged.write_text(json.dumps(report, indent=2))
        staged.replace(self.out_dir / "round.json")  # a reader never sees half a report
        self.service.update_state(report=str(self.out_dir / "round.json"), report_round=round_id,
                                  every_card_placed=check["every_card_placed"], checked_against=against)

    # --- commands --------------------------------------------------------------------------------
    def start(self, request: StartRequest) -> dict:
        if self._thread is not None and self.service.state["phase"] in ENDED:
            self._thread.join(5)  # a round that says it ended is writing its last words
        if self._thread is not None and self._thread.is_alive():
            raise NotReady(self._running())
        cards = [str(c) for c in parse_cards(request.cards, count=13)] if request.cards is not None else None
        round_id = self.journal.new_round({"seed": request.seed, "cards": cards, "token": secrets.token_hex(4),
                                           "deal": self.config.cell.deal.value})
        self._launch(round_id)
        return {"round": round_id}

    def _running(self) -> str:
        """Why no round can start now, and the user's choices."""
        state = self.service.state
        hold = (state.get("hold") or {}).get("reason")
        if state["phase"] == "stale":
            return (f"round {self.round.round_id} is still running, unfinished from an earlier start, and cannot go "
                    f"on: {hold}")
        return (f"round {self.round.round_id} is still running ({state['phase']}{': ' + hold if hold else ''}): let it "
                "finish (it goes on by itself; `poker-robot up` keeps the cell running for it) or abandon it with "
                "`poker-robot abandon` (conductor/@cmd/abort)")

    def _active(self) -> Round:
        if self.round is None or self._thread is None or not self._thread.is_alive():
            raise NotReady("no round is running")
        return self.round

    def pause(self) -> dict:
        self._active().pause()
        return {"pausing": True}

    def resume(self) -> dict:
        self._active().resume()
        return {"resumed": True}

    def abort(self) -> dict:
        self._active().abort()
        return {"aborting": True}

    def confirm(self, request: ConfirmRequest) -> dict:
        read = [str(c) for c in parse_cards(request.read, count=13)] if request.read is not None else None
        self._active().confirm(read)
        return {"confirmed": True}

    def close(self) -> None:
        if self.round is not None:
            self.round.stop()  # not an abort: the journal keeps the round for the next start
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.cell.close()
        self.service.close()
        self.journal.close()


def main(argv=None) -> int:
    return run_service("poker-conductor", "round conductor", ConductorService, argv)
