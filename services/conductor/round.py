"""The paper's round as a state machine: wait for the deal; get-card thirteen times; photo
pose; photo and detect (another look, up to a limit, then ask a person); arrange; show the result
(and wait for a person's confirmation when asked to); play the front, the middle, the back; a
last photo of the rack, which the report checks for cards left in it.

Every step goes through the journal, written before it is reported done. Failures are states:
a service that disappears or an arm fault pauses the round with the reason, and the round goes
on when the cause clears; a read that still fails after the last photo waits for a person.
Domain logic only: the other services are reached through the ``Cell`` interface.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Protocol

from services.core.cell import NUDGES, PLACES, PLACE_SIZES
from services.core.config import ConductorConfig
from services.core.errors import NoSuchService, NotReady, PokerError, RemoteError, Timeout
from .journal import Journal

# small shifts of the photo pose (mm, deg) for another look when a read fails
WAITING_CODES = {"fault", "not_ready", "transport", "timeout", "no_such_service"}


class Cell(Protocol):
    """What a round needs from the rest of the cell (the service layer implements it)."""

    def deal(self, seed: int | None, cards: list[str] | None) -> list[str] | None: ...
    def get_card(self, slot: int, op: str) -> dict: ...
    def photo_pose(self, offset: list[float], op: str) -> dict: ...
    def detect(self) -> dict: ...
    def arrange(self, cards: list[str], slots: dict[str, int]) -> dict: ...
    def play_card(self, slot: int, place: str, index: int, op: str) -> dict: ...
    def carry(self, to: dict, op: str) -> dict: ...
    def look_at_table(self, op: str) -> dict: ...  # cell.deal = "table": the cards seen in the deal area
    def take_card(self, slot: int, card: dict, op: str) -> dict: ...  # a loose card seen there into ``slot``
    def arm_state(self) -> dict: ...
    def alive(self, service: str) -> bool: ...
    def linked(self) -> bool: ...  # whether the conductor itself reaches the cell (its router)
    def world(self) -> dict: ...
    def show(self, round_state: dict) -> dict: ...


class Aborted(Exception):
    pass


class Stopped(Exception):
    """The conductor is shutting down: the round stays unfinished in the journal."""


@dataclass
class Hold:
    reason: str
    service: str | None = None  # resume by itself when this service is back
    fault: bool = False  # resume by itself when the arm's fault is cleared
    name: str | None = None  # what kind of hold, for those who answer it: "link_lost", "card_unknown"


CHECKED_AGAINST = {
    "twin": "the twin's world: where every card lies in the simulated cell",
    "bookkeeping": "the conductor's own bookkeeping only: what the arm's skills replied (a real cell has no "
                   "world state to compare with)",
}

ASKED = {"read": "the 13 cards (its photos could not be read)", "approval": "the approval of the hands",
         "settle": "a person's word that the card of an interrupted skill is in its place"}

ANSWERS = ("Confirm: `poker-robot confirm` (conductor/@cmd/confirm with {}); resume: `poker-robot resume` "
           "(conductor/@cmd/resume); abort: `poker-robot abort` (conductor/@cmd/abort)")


@dataclass(frozen=True)
class Skill:
    """A card move, as a cut one is settled: where its card comes from and goes to, how it is run
    again from the start, and what carries the card on from the sucker."""

    name: str
    card: str | None
    source: dict
    target: dict
    redo: Callable[[str], dict]
    carry: dict


def describe(where: dict | None) -> str:
    if where is None:
        return "nowhere in the twin"
    if where["where"] == "rack":
        return f"in rack slot {where['slot']}"
    if where["where"] == "play":
        return f"on {where['place']} {where['index']}"
    return {"box": "in the get-card box", "cup": "on the sucker"}.get(where["where"], f"on the {where['where']}")

SERVICE_OF_STEP = {"deal": "sim", "get": "arm", "photo": "arm", "detect": "detector", "arrange": "strategy", "play": "arm"}


class Round:
    def __init__(self, cell: Cell, journal: Journal, settings: ConductorConfig, notify: Callable[[dict], None]):
        self.cell = cell
        self.journal = journal
        self.settings = settings
        self.notify = notify
        self._resume = threading.Event()
        self._confirmed = threading.Event()
        self._pause_asked = threading.Event()
        self._abort = threading.Event()
        self._stop = threading.Event()
        self._manual_read: list[str] | None = None
        self._settled = False  # a person said the card of a cut skill is in its place
        self._token = ""
        self._asking = threading.Lock()
        self._awaiting: str | None = None  # what a person's confirm answers now: "read" or "approval"
        self.round_id: int | None = None
        self.holds: list[dict] = []  # every hold of the round, journaled: what it waited for, how long
        self.state: dict = {"phase": "idle", "step": None, "cards": [], "arrangement": None, "last_error": None,
                            "timings": {}, "round": None, "hold": None}

    # --- controls (from the service layer, any thread) ----------------------------------------
    def pause(self) -> None:
        self._pause_asked.set()

    def resume(self) -> None:
        self._pause_asked.clear()
        self._resume.set()

    def abort(self) -> None:
        self._abort.set()
        self._resume.set()
        self._confirmed.set()

    def stop(self) -> None:
        self._stop.set()
        self._resume.set()
        self._confirmed.set()

    def confirm(self, read: list[str] | None = None) -> None:
        """A person's answer to what the round asks now: the 13 cards it could not read, or the
        approval of the hands. Refused at any other time, so it never counts for a later question."""
        with self._asking:
            wanted = "read" if read is not None else ("settle" if self._awaiting == "settle" else "approval")
            if self._awaiting != wanted:
                now = f"it asks for {ASKED[self._awaiting]}" if self._awaiting else "it asks for nothing now"
                raise NotReady(f"the round does not ask for {ASKED[wanted]}: {now}")
            self._awaiting = None
            if wanted == "approval":
                self._confirmed.set()
                return
            if wanted == "read":
                self._manual_read = list(read)
            self._settled = wanted == "settle"
            self._resume.set()

    def _ask(self, what: str | None) -> None:
        with self._asking:
            self._awaiting = what

    # --- the round -------------------------------------------------------------------------
    def _publish(self, **changes) -> None:
        self.state.update(changes)
        self.notify(dict(self.state))

    def run(self, round_id: int) -> dict:
        """Play round ``round_id`` to its end (or continue it, after a restart)."""
        self.round_id = round_id
        record = self.journal.round(round_id)
        request, facts = record["request"], record["facts"]
        self._token = request.get("token", "")
        self.state["timings"] = facts.get("timings", {})
        self.holds = facts.get("holds", [])
        cards = self.journal.last_cards(round_id) or [{"card": None, "where": "box", "slot": None} for _ in range(13)]
        self._publish(round=round_id, cards=cards, arrangement=facts.get("arrangement"), last_error=None)
        try:
            self._check_world(facts.get("deal"))
            self._play(request)
            self.journal.set_status(round_id, "done")
            self._publish(phase="done", step=None)
        except Aborted:
            self.journal.set_status(round_id, "aborted")
            self._publish(phase="aborted", step=None)
        except Stopped:
            self._publish(phase="stopped")
        return dict(self.state)

    def _play(self, request: dict) -> None:
        rid = self.round_id
        deal = self._phase("dealing", "deal", lambda: self._step("deal", lambda: {
            "dealt": self.cell.deal(request.get("seed"), request.get("cards"))}))
        dealt = deal.get("dealt")
        table = request.get("deal") == "table"
        if dealt:
            self.journal.set_fact(rid, "deal", dealt)
        for k, entry in enumerate(self.state["cards"]):
            if entry["where"] == "box" and table:
                entry["where"] = "deal"  # loose in the deal area: which card is which, nobody knows yet
            elif entry["where"] == "box" and dealt:
                entry["card"] = dealt[12 - k]  # the last card dealt lies on top
        get = self._take_from_table if table else self.cell.get_card
        for slot in range(13):
            self._phase("getting", "get_cards", lambda s=slot: self._step(
                f"get {s}", lambda: get(s, self._op(f"get {s}")),
                moved=lambda s=s: self._card_to(s, {"where": "rack", "slot": s}), skill=self._get_skill(s, get)))
        read = self._read_cards()
        arrangement = self._phase("arranging", "arrange", lambda: self._step(
            "arrange", lambda: self.cell.arrange([read[s] for s in range(13)], {read[s]: s for s in range(13)})))
        self.journal.set_fact(rid, "arrangement", arrangement)
        self._publish(arrangement=arrangement)
        shown = self._step("show", lambda: self.cell.show(dict(self.state)))
        if self.settings.confirm:
            self._phase("confirming", "confirm", lambda: self._step("confirm", self._wait_for_confirmation))
        for place in PLACES:
            for index, card in enumerate(arrangement[place]):
                slot = arrangement["slots"][card]
                name = f"play {place} {index}"
                self._phase("playing", "play", lambda n=name, s=slot, p=place, i=index: self._step(
                    n, lambda: self.cell.play_card(s, p, i, self._op(n)),
                    moved=lambda: self._card_to(s, {"where": "play", "place": p, "index": i}),
                    skill=self._play_skill(n, s, p, i)))
        self.journal.set_fact(rid, "shown", shown)
        self._final_look()

    def _get_skill(self, slot: int, get: Callable[[int, str], dict]) -> Skill:
        source = {"where": "deal" if get == self._take_from_table else "box"}
        return Skill(f"get {slot}", self.state["cards"][slot]["card"], source,
                     {"where": "rack", "slot": slot}, lambda op: get(slot, op), {"slot": slot})

    def _take_from_table(self, slot: int, op: str) -> dict:
        """cell.deal = "table": a new photo of the deal area (cards shift), the first card found
        whole (nothing on it) taken into ``slot``. A card that cannot be found, a double pick, or a
        card that left the sucker on its way: a named hold for a person, never a guess."""
        while True:
            look = self._call(f"get {slot} look", lambda: self.cell.look_at_table(self._op(f"look {slot} {time.time():.3f}")))
            tops = [c for c in look["cards"] if c["top"]]
            self._publish(table={"picture": look["picture"], "whole": len(tops), "in_part": len(look["cards"]) - len(tops)})
            if not tops:
                seen = (f"{len(look['cards'])} seen in part" if look["cards"] else
                        "the area is empty: two cards may have gone into one slot (a double pick), or one fell elsewhere")
                self._wait(Hold(f"get {slot}: {13 - slot} cards are still to be racked, but none lies whole in the deal "
                                f"area ({seen}; {look['picture']}): lay them face down in the area, not all under one "
                                "another, and resume", name="card_not_found"), "waiting_for_person")
                continue
            try:
                result = self.cell.take_card(slot, tops[0], op)
            except RemoteError as exc:
                if exc.code == "double_pick":
                    self._wait(Hold(f"get {slot}: double pick: {exc.message}. Take the cards off the sucker, lay them face "
                                    "down in the deal area and resume", name="double_pick"), "waiting_for_person")
                elif exc.code == "skill_failed" and "released" in exc.message:
                    self._card_left_the_sucker(slot)
                else:
                    raise
                continue
            picked = [e.split()[1] for e in result.get("events", []) if e.startswith("picked ")]
            self.state["cards"][slot]["card"] = picked[0] if picked else None
            return result

    def _card_left_the_sucker(self, slot: int) -> None:
        """The card was not on the sucker at the rack. Fallen back into the deal area, it is just
        looked for again; anywhere else (or where there is no world to ask) a person is asked."""
        try:
            world = self.cell.world() if self.cell.alive("sim") else None
        except PokerError:
            world = None
        if world is not None:
            off = {c: w for c, w in world["cards"].items() if w["where"] == "table"}
            if not off:
                return
            where = "; ".join(f"{c} at ({w['x']:.0f}, {w['y']:.0f}) mm" for c, w in off.items())
            why = f"it fell off the sucker outside the deal area: {where}"
        else:
            why = "it left the sucker on the way"
        self._wait(Hold(f"get {slot}: the card is not in rack slot {slot}: {why}. Lay it face down in the deal area "
                        "and resume", name="card_dropped"), "waiting_for_person")

    def _play_skill(self, name: str, slot: int, place: str, index: int) -> Skill:
        return Skill(name, self.state["cards"][slot]["card"], {"where": "rack", "slot": slot},
                     {"where": "play", "place": place, "index": index},
                     lambda op: self.cell.play_card(slot, place, index, op), {"place": place, "index": index})

    # --- a round continued, a skill cut in the middle ---------------------------------------------
    def _check_world(self, deal: list[str] | None) -> None:
        """A round the twin dealt continues only on a twin that still holds its cards; a fresh
        twin never inherits it silently: the round waits, saying so, until it is abandoned."""
        while deal:
            try:
                held = set(self.cell.world()["cards"]) if self.cell.alive("sim") else None
            except PokerError:
                held = None
            if held == set(deal):
                return
            what = "no twin answers" if held is None else (
                "the twin holds none of its cards (a fresh twin)" if not held else "the twin holds another deal")
            self._wait(Hold(f"round {self.round_id} was interrupted and its world is gone: {what}, so it cannot go on. "
                            "Abandon it: `poker-robot abandon` (or conductor/@cmd/abort), then start a new round; "
                            "resume looks again", service="sim" if held is None else None), "stale")

    def _settle(self, skill: Skill, exc: RemoteError) -> dict:
        """A skill an earlier arm process started and never finished: never run it again blindly.
        On the twin its world says where the card is; anywhere else a person does."""
        if self._arm_backend() == "sim":
            card = skill.card or self._card_of(skill)
            if card is not None:
                return self._settle_by_world(replace(skill, card=card))
        return self._settle_by_person(skill, exc.message)

    def _card_of(self, skill: Skill) -> str | None:
        """The card of a cut skill that names none (a table take: which card its photo chose, only
        the twin knows): the one at its target, else the one on the sucker, else one still where
        it came from (then none was taken, and the skill runs again)."""
        world = self._call(skill.name, self.cell.world)
        for found in ([c for c, w in world["cards"].items() if w == skill.target], [world.get("attached")],
                      [c for c, w in world["cards"].items() if {k: w.get(k) for k in skill.source} == skill.source]):
            if found and found[0]:
                return found[0]
        return None

    def _arm_backend(self) -> str | None:
        try:
            return self.cell.arm_state().get("backend")
        except PokerError:
            return None

    def _settle_by_world(self, skill: Skill) -> dict:
        attempt = 0
        while True:
            attempt += 1
            where = self._call(skill.name, self.cell.world)["cards"].get(skill.card)
            if where == skill.target:
                return {"done": skill.name, "settled": f"the twin's world shows {skill.card} {describe(where)}"}
            if where is not None and where["where"] == "cup":
                action = lambda: self.cell.carry(skill.carry, self._op(f"{skill.name} carry {attempt}"))  # noqa: E731
            elif where is not None and {k: where.get(k) for k in skill.source} == skill.source:
                action = lambda: skill.redo(self._op(f"{skill.name} again {attempt}"))  # noqa: E731
            else:
                return self._settle_by_person(skill, f"the arm restarted in the middle of {skill.name} and the twin "
                                                     f"shows {skill.card} {describe(where)}")
            result = self._call(skill.name, action, settle=lambda exc: None)
            if result is not None:
                return result

    def _card_unknown(self, skill: Skill, exc: PokerError) -> dict | None:
        """The arm went out of reach while it moved a card, and the conductor still reaches the
        cell: where the card is now, nobody here knows, so the round waits for a person and does
        not guess. Once the arm answers again it is asked what the same op did (its record
        answers: done, still running, or cut), or a person says the card is in its place."""
        card, target = skill.card or "its card", describe(skill.target)
        self._settled = False
        self._wait(Hold(f"{skill.name}: the arm went out of reach in the middle of it ({exc}): where {card} is now "
                        f"(on the sucker, dropped, or {target}) is unknown, and the round does not guess. Once the "
                        f"arm answers again the round asks it what this op did; or put {card} {target} by hand and "
                        f"confirm; or abort. {ANSWERS}", service="arm", name="card_unknown"),
                   "waiting_for_person", awaiting="settle")
        return {"done": skill.name, "settled": f"a person put {card} {target}"} if self._settled else None

    def _settle_by_person(self, skill: Skill, why: str) -> dict:
        card, target, source = skill.card or "its card", describe(skill.target), describe(skill.source)
        while True:
            self._settled = False
            self._wait(Hold(f"{skill.name}: {why}. Put {card} {target} by hand and confirm; or put it back {source} "
                            f"and resume to run {skill.name} again; or abort. {ANSWERS}"), "waiting_for_person",
                       awaiting="settle")
            if self._settled:
                return {"done": skill.name, "settled": f"a person put {card} {target}"}
            result = self._call(skill.name, lambda: skill.redo(self._op(f"{skill.name} again {time.time():.3f}")),
                                settle=lambda exc: None)
            if result is not None:
                return result

    def _final_look(self) -> None:
        """A photo of the emptied rack: what the report checks beyond the bookkeeping."""
        self._phase("photo", "final_photo", lambda: self._step(
            "photo final", lambda: self.cell.photo_pose(NUDGES[0], self._op(f"photo final {time.time():.0f}"))))
        seen = self._phase("detecting", "final_photo", lambda: self._step("detect final", self.cell.detect))
        self.journal.set_fact(self.round_id, "final_photo", {"cards": seen.get("cards") or [],
                                                             "annotated": seen.get("annotated")})

    def _read_cards(self) -> dict[int, str]:
        """Photo pose, photo, detect; another look on a failed read; then a person decides."""
        done = self.journal.step(self.round_id, "read")
        if done and done["status"] == "done":
            return {int(k): v for k, v in done["detail"]["read"].items()}
        self.journal.start_step(self.round_id, "read", {})
        problem = None
        while True:
            for attempt in range(self.settings.photo_attempts):
                self._phase("photo", "photo", lambda a=attempt: self._call(
                    f"photo {a}", lambda: self.cell.photo_pose(NUDGES[a % len(NUDGES)], self._op(f"photo {a} {time.time():.0f}"))))
                result = self._phase("detecting", "detect", lambda: self._call("detect", self.cell.detect))
                self.state["detection"] = {k: result.get(k) for k in ("ok", "problem", "annotated")}
                if result["ok"]:
                    read = {c["slot"]: c["card"] for c in result["cards"]}
                    return self._finish_read(read, result)
                problem = result["problem"]
                self._publish(last_error=f"photo {attempt + 1}: {problem}")
            self._manual_read = None
            self._wait(Hold(f"the cards could not be read after {self.settings.photo_attempts} photos ({problem}); "
                            "confirm with the 13 cards in slot order, or resume to look again"), "waiting_for_person",
                       awaiting="read")
            if self._manual_read is not None:
                read = dict(enumerate(self._manual_read))
                return self._finish_read(read, {"manual": True})

    def _finish_read(self, read: dict[int, str], result: dict) -> dict[int, str]:
        for slot, card in read.items():
            self.state["cards"][slot]["card"] = card
        detail = {"read": {str(k): v for k, v in read.items()}, "cards": result.get("cards"),
                  "annotated": result.get("annotated")}
        self.journal.finish_step(self.round_id, "read", detail, self.state["cards"])
        self.journal.set_fact(self.round_id, "read", [read[s] for s in range(13)])
        self._publish(cards=self.state["cards"])
        return read

    def _wait_for_confirmation(self) -> dict:
        self._confirmed.clear()
        self._ask("approval")
        self._publish(phase="confirming", hold={"reason": "waiting for a person to confirm the hands"})
        try:
            while not self._confirmed.wait(0.2):
                self._halt_if_asked()
        finally:
            self._ask(None)
        self._halt_if_asked()
        self._publish(hold=None)
        return {"confirmed": time.time()}

    # --- step machinery -------------------------------------------------------------------------
    def _op(self, name: str) -> str:
        """An operation id no other round shares, even in another journal (the arm keeps them)."""
        return f"round{self.round_id}{'.' + self._token if self._token else ''}:{name}"

    def _phase(self, phase: str, timing: str, body: Callable[[], dict]) -> dict:
        self._publish(phase=phase)
        wall0 = time.monotonic()
        robot0, lost0 = self._robot_time()
        try:
            return body()
        finally:
            t = self.state["timings"].setdefault(timing, {"wall_s": 0.0, "robot_s": 0.0})
            t["wall_s"] = round(t["wall_s"] + time.monotonic() - wall0, 3)
            robot1, lost1 = self._robot_time()
            lost = lost0 or lost1 or (robot1 < robot0 and f"the arm's robot time went back from {robot0:g} s "
                                                          f"to {robot1:g} s (a restarted arm)")
            if lost:
                t["robot_s_lost"] = lost  # robot_s then leaves this stretch out
            else:
                t["robot_s"] = round(t["robot_s"] + robot1 - robot0, 3)
            self.journal.set_fact(self.round_id, "timings", self.state["timings"])

    def _robot_time(self) -> tuple[float, str | None]:
        """The arm's robot time, or why it could not be had."""
        try:
            return float(self.cell.arm_state()["robot_time_s"]), None
        except PokerError as exc:
            return 0.0, f"the arm's robot time could not be read: {exc}"
        except (KeyError, TypeError, ValueError) as exc:
            return 0.0, f"the arm's state holds no robot time ({exc!r})"

    def _step(self, name: str, action: Callable[[], dict], moved: Callable[[], None] | None = None,
              skill: Skill | None = None) -> dict:
        """Run a journaled step once: a step already done is not run again; a card move the arm
        reports cut in the middle is settled (``_settle``), never run twice."""
        done = self.journal.step(self.round_id, name)
        if done and done["status"] == "done":
            return done["detail"]
        self.journal.start_step(self.round_id, name, {})
        result = self._call(name, action, settle=(lambda exc: self._settle(skill, exc)) if skill else None,
                            lost=(lambda exc: self._card_unknown(skill, exc)) if skill else None)
        if moved is not None:
            moved()
        self.journal.finish_step(self.round_id, name, result, self.state["cards"])
        self._publish(cards=self.state["cards"])
        return result

    def _call(self, name: str, action: Callable[[], dict],
              settle: Callable[[RemoteError], dict | None] | None = None,
              lost: Callable[[PokerError], dict | None] | None = None) -> dict | None:
        """``action``, retried after every hold until it succeeds or the round is aborted; an
        ``interrupted`` skill goes to ``settle``, a card move whose arm was there when asked and
        then went out of reach to ``lost``; an answer of theirs is returned (None: run ``action``
        again, as it was)."""
        service = SERVICE_OF_STEP.get(name.split()[0])
        while True:
            self._checkpoint()
            self._publish(step=name)
            asked = lost is not None and self.cell.alive(service)  # a card move sent to an arm that is there
            try:
                return action()
            except (NoSuchService, Timeout) as exc:
                if not self.cell.linked():
                    self._wait(Hold(f"{name}: the conductor lost its link to the cell ({exc}); the round goes on "
                                    f"by itself once the link is back and the {service} answers again",
                                    service=service, name="link_lost"))
                elif not asked:
                    self._wait(Hold(f"{name}: {exc}", service=service))
                elif (result := lost(exc)) is not None:
                    return result
            except RemoteError as exc:
                if exc.code == "interrupted" and settle is not None:
                    return settle(exc)
                if exc.code in WAITING_CODES:
                    fault = exc.code == "fault"
                    cleared = "; it goes on once the fault is cleared (arm/@cmd/clear_fault)" if fault else ""
                    self._wait(Hold(f"{name}: {exc.message}{cleared}", service=SERVICE_OF_STEP.get(name.split()[0]),
                                    fault=fault))
                else:
                    self._wait(Hold(f"{name} failed: {exc.code}: {exc.message}; resume to try again"), "waiting_for_person")

    def _halt_if_asked(self) -> None:
        if self._stop.is_set():
            raise Stopped()
        if self._abort.is_set():
            raise Aborted()

    def _checkpoint(self) -> None:
        self._halt_if_asked()
        if self._pause_asked.is_set():
            self._wait(Hold("paused by a person"))

    def _wait(self, hold: Hold, phase: str = "paused", awaiting: str | None = None) -> None:
        previous = self.state["phase"]
        self._resume.clear()
        self._ask(awaiting)
        record = {"step": self.state["step"], "phase": phase, "name": hold.name, "reason": hold.reason,
                  "since": time.time(), "until": None}
        self.holds.append(record)
        self.journal.set_fact(self.round_id, "holds", self.holds)
        self._publish(phase=phase, hold={"reason": hold.reason, "name": hold.name}, last_error=hold.reason)
        try:
            while not self._resume.wait(0.2):
                self._halt_if_asked()
                if hold.service and not self._pause_asked.is_set() and self.cell.alive(hold.service):
                    if not hold.fault or not self._arm_fault():
                        break
                if hold.fault and not hold.service and not self._arm_fault():
                    break
        finally:
            self._ask(None)
            record["until"] = time.time()
            self.journal.set_fact(self.round_id, "holds", self.holds)
        self._halt_if_asked()
        self._publish(phase=previous, hold=None)

    def _arm_fault(self) -> bool:
        try:
            return bool(self.cell.arm_state().get("fault"))
        except PokerError:
            return True

    def _card_to(self, slot: int, where: dict) -> None:
        entry = self.state["cards"][slot]
        self.state["cards"][slot] = {"card": entry["card"], "slot": slot, **where}


def placement_check(arrangement: dict, final: dict, against: str, photo: dict | None, accept: float) -> dict:
    """Whether every card ended where its hand says, ``final`` being ``{card: where}`` from
    ``against`` (a key of CHECKED_AGAINST); where the round took a final rack photo, also that
    no card of the round is seen in the rack at least ``accept`` sure."""
    expected = expected_places(arrangement)
    check = {"against": against, "checked": CHECKED_AGAINST[against],
             "misplaced": sorted(c for c, where in expected.items() if final.get(c) != where)}
    if photo is not None:
        check["rack_photo"] = photo.get("annotated")
        check["left_in_rack"] = sorted({c["card"] for c in photo["cards"]
                                        if c["card"] in expected and c["confidence"] >= accept})
    check["every_card_placed"] = not check["misplaced"] and not check.get("left_in_rack")
    return check


def bookkept_places(cards: list[dict]) -> dict[str, dict]:
    """The round's own record of where each card is, written as the twin writes its world (a
    card's rack slot is where it is only while it is in the rack)."""
    return {e["card"]: {k: v for k, v in e.items() if k != "card" and (k != "slot" or e["where"] == "rack")}
            for e in cards}


def expected_places(arrangement: dict) -> dict[str, dict]:
    """Where each card of an arrangement must end: ``{card: {"where": "play", "place", "index"}}``."""
    return {card: {"where": "play", "place": place, "index": i}
            for place in PLACES for i, card in enumerate(arrangement[place][:PLACE_SIZES[place]])}
