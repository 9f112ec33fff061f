"""Faults between the hosts of the secured cell (tests/netns.py: the router, the arm with its twin,
the other services and a person's console each on a network namespace of its own, TLS with mutual
authentication and the router's access control, every link's lease 2 s as in configs/secure.toml).
A round is played through each fault, and afterwards the twin's world, the conductor's journal and
the arm's record of its ops are read from their files:

- the services' cable pulled for 5 s in the middle of a get-card and plugged back: the round holds,
  saying its link is lost, and completes; the cut get-card ran once (the arm answered the asked-again
  op from its record), every card was picked exactly twice (box to rack, rack to play), none lost;
- the router killed in the middle of a play-card and started again: the same;
- the arm's host cut off while the arm moves: the arm finishes its motion on its own, and the
  conductor, which cannot know where the card on the sucker is, holds for a person
  (``card_unknown``) instead of guessing; once the arm answers again, its record settles the op.

Packet loss and delay (``tc netem``) are left out: this kernel has no netem queueing discipline
(``tc qdisc add ... netem`` answers "Specified qdisc kind is unknown"), see docs/security.md.
"""
from __future__ import annotations

import json
import sqlite3
import time
from contextlib import closing
from pathlib import Path

import pytest

from services.conductor.journal import Journal
from services.core.zservice import wait_until
from tests.netns import SERVICE_HOST, Console, SecureCell, network_hosts

LEASE_S = 2.0  # as configs/secure.toml
CUT_S = 5.0
SLOT = 4  # the get-card cut in the middle
ENDED = ("idle", "done", "aborted", "failed", "stopped")


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """The cell on its hosts, the arm's twin moving at a fifth of real time (a skill lasts about a
    second, so a fault lands in the middle of one), and an operator's console on the fourth host."""
    tmp = tmp_path_factory.mktemp("faults")
    with network_hosts() as hosts:
        made = SecureCell(hosts, tmp, lease_s=LEASE_S, extra={"arm": "[sim]\ntime_scale = 0.2\n"})
        operator = made.console("x", "operator")
        assert operator.alive(*SERVICE_HOST)
        yield made, operator


def new_round(operator: Console) -> int:
    """A round on a fresh deal, after any a failed test left running has been aborted."""
    if operator.state("conductor")["phase"] not in ENDED:
        operator.call("conductor", "abort")
        assert operator.wait("conductor", 60, match={"phase": "aborted"})["matched"]
    return operator.call("conductor", "start", {"seed": 7})["round"]


def moving(operator: Console, activity: str) -> None:
    """Until the arm is in the middle of ``activity`` (its first words)."""
    seen = operator.wait("arm", 120, match={"busy": True}, prefix={"activity": activity})
    assert seen["matched"], seen["state"]


def report_of(cell: SecureCell, operator: Console, rid: int) -> dict:
    """Round ``rid``'s report, once the round is done."""
    end = operator.wait("conductor", 240, match={"phase": "done", "round": rid}, ends={"phase": ["failed", "aborted"]})
    assert end["matched"], end["state"]
    path = cell.tmp / "round" / "round.json"

    def written() -> bool:
        return path.exists() and json.loads(path.read_text())["round"] == rid
    assert wait_until(written, 30, 0.1)
    return json.loads(path.read_text())


def ops_of(cell: SecureCell, rid: int) -> dict[str, str]:
    """The arm's record of round ``rid``'s ops: ``{step: status}`` (an op is its round's prefix, then the step)."""
    with closing(sqlite3.connect(f"file:{cell.journal}.arm-ops?mode=ro", uri=True)) as db:
        rows = db.execute("SELECT op, status FROM ops WHERE op LIKE ?", (f"round{rid}.%",)).fetchall()
    return {op.split(":", 1)[1]: status for op, status in rows}


def world(cell: SecureCell) -> dict:
    """The twin's world, as its host keeps it on disk (written after every change)."""
    return json.loads(Path(f"{cell.journal}.twin.json").read_text())


def check_nothing_twice_nothing_lost(cell: SecureCell, operator: Console, rid: int, report: dict, step: str) -> None:
    """Every card placed and picked exactly twice; the held ``step`` answered by the arm from its
    record of the op (it did not run again); every op of the round ran once, none was settled."""
    twin = operator.state("sim")
    assert report["every_card_placed"] and report["final"] == twin["cards"], report["placement_check"]
    assert twin["picks"] == {card: 2 for card in report["deal"]}
    journal = Journal(cell.journal)
    try:
        assert journal.step(rid, step)["detail"].get("repeated") is True, journal.step(rid, step)
    finally:
        journal.close()
    ops = ops_of(cell, rid)
    assert set(ops.values()) == {"done"} and {f"get {s}" for s in range(13)} <= set(ops), ops
    assert not [op for op in ops if " again " in op or " carry " in op], ops


@pytest.mark.timeout(300)
def test_the_services_cable_pulled_mid_get_card_holds_the_round_which_then_completes(cell):
    cell, operator = cell
    rid = new_round(operator)
    moving(operator, f"get_card {SLOT}")
    cell.hosts.cut("s")
    try:
        time.sleep(CUT_S)
    finally:
        cell.hosts.restore("s")
    report = report_of(cell, operator, rid)
    lost = [h for h in report["holds"] if h["name"] == "link_lost"]
    assert [h["step"] for h in lost] == [f"get {SLOT}"], report["holds"]
    assert "lost its link to the cell" in lost[0]["reason"] and lost[0]["until"] > lost[0]["since"]
    check_nothing_twice_nothing_lost(cell, operator, rid, report, f"get {SLOT}")


@pytest.mark.timeout(300)
def test_the_router_killed_mid_play_and_started_again(cell):
    cell, operator = cell
    rid = new_round(operator)
    moving(operator, "play_card")
    step = operator.state("conductor")["step"]
    cell.kill_router()
    cell.router = cell.start_router()
    report = report_of(cell, operator, rid)
    lost = [h for h in report["holds"] if h["name"] == "link_lost"]
    assert [h["step"] for h in lost] == [step], (step, report["holds"])
    check_nothing_twice_nothing_lost(cell, operator, rid, report, step)


@pytest.mark.timeout(300)
def test_the_arms_host_cut_off_while_it_moves(cell):
    cell, operator = cell
    rid = new_round(operator)
    moving(operator, f"get_card {SLOT}")
    cell.hosts.cut("a")
    try:
        held = operator.wait("conductor", 60, match={"phase": "waiting_for_person"})
        assert held["matched"], held["state"]
        by_slot = [entry["card"] for entry in held["state"]["cards"]]
        card = by_slot[SLOT]
        hold = held["state"]["hold"]
        assert hold["name"] == "card_unknown" and f"get {SLOT}" in hold["reason"] and card in hold["reason"], hold
        assert "is unknown" in hold["reason"] and "poker-robot confirm" in hold["reason"]
        # the arm, cut off, finishes its own motion: the op is done in its record, the card in its slot
        assert wait_until(lambda: ops_of(cell, rid).get(f"get {SLOT}") == "done", 30, 0.1), ops_of(cell, rid)
        after = world(cell)
        assert after["cards"][card]["where"] == "rack" and after["cards"][card]["slot"] == SLOT
        assert after["attached"] is None
        # the conductor has not guessed meanwhile: it still holds, and no other card has moved
        assert operator.state("conductor")["phase"] == "waiting_for_person"
        assert after["picks"] == {by_slot[s]: 1 for s in range(SLOT + 1)}
        assert set(ops_of(cell, rid)) == {f"get {s}" for s in range(SLOT + 1)}
    finally:
        cell.hosts.restore("a")
    report = report_of(cell, operator, rid)
    unknown = [h for h in report["holds"] if h["name"] == "card_unknown"]
    assert [h["step"] for h in unknown] == [f"get {SLOT}"] and unknown[0]["phase"] == "waiting_for_person"
    check_nothing_twice_nothing_lost(cell, operator, rid, report, f"get {SLOT}")
