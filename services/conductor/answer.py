"""A person's answers to a round, from the command line, and how a waiting round says so.

    poker-robot confirm [--read C1 ... C13]   approve the hands, say a cut skill's card is in its
                                              place, or give the 13 cards the photos could not read
    poker-robot resume                        go on after a pause or a hold
    poker-robot abort                         end the running round
    poker-robot abandon                       end an unfinished round: through the conductor, or
                                              in the journal when no conductor runs
"""
from __future__ import annotations

import json
import time

import zenoh

from services.core.config import CellConfig, ZenohConfig, ZenohMode
from services.core.errors import NoSuchService, PokerError, RemoteError
from services.core.zservice import Client, open_session, wait_until
from .journal import Journal

ASKING = ("waiting_for_person", "confirming", "paused", "stale")


def how_to_answer(prefix: str, endpoint: str) -> str:
    """The exact commands (and keys) that answer a waiting round of the cell at ``endpoint``."""
    at = f"--connect {endpoint}"
    z = f"zenoh --mode client --connect {endpoint} --cfg scouting/multicast/enabled:false get -s"
    return (f"  answer: poker-robot confirm {at} [--read C1 ... C13] | poker-robot resume {at} | "
            f"poker-robot abort {at}\n  or: {z} '{prefix}/conductor/@cmd/{{confirm,resume,abort}}' -v '{{}}'")


def phase_printer(prefix: str, endpoint: str):
    """A subscriber callback printing each phase event; a round that waits for a person says at
    once why and how to answer it."""
    def show(sample) -> None:
        event = json.loads(sample.payload.to_bytes())
        reason = f" ({event['reason']})" if event.get("reason") else ""
        print(f"[{time.strftime('%H:%M:%S')}] round {event['round']}: {event['phase']}{reason}", flush=True)
        if event["phase"] in ASKING and event.get("reason"):
            print(how_to_answer(prefix, endpoint), flush=True)
    return show


def answer(config: CellConfig, endpoint: str, verb: str, read: list[str] | None) -> int:
    """``confirm``, ``resume``, ``abort`` or ``abandon``, printing what happened."""
    try:
        session = open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,)))
    except zenoh.ZError:
        if verb == "abandon":
            return _abandon_in_journal(config)
        raise PokerError(f"no cell answers at {endpoint} (is `poker-robot up` running?)") from None
    with session:
        client = Client(session, config.prefix)
        try:
            if verb == "abandon":
                return _abandon(client)
            reply = client.call("conductor", verb, {"read": read} if read else {}, timeout=10)
        except NoSuchService:
            if verb == "abandon":
                return _abandon_in_journal(config)
            raise
        print(f"{verb}: {json.dumps(reply)}")
        return 0


def _abandon(client: Client) -> int:
    try:
        client.call("conductor", "abort", timeout=10)
    except RemoteError as exc:
        if exc.code != "not_ready":
            raise
        print("no round to abandon: the conductor runs none")
        return 0
    rid = client.state("conductor")["round"]
    if not wait_until(lambda: client.state("conductor")["phase"] == "aborted", 30, 0.1):
        raise PokerError(f"round {rid} did not end within 30 s of the abort")
    print(f"round {rid} abandoned")
    return 0


def _abandon_in_journal(config: CellConfig) -> int:
    journal = Journal(config.conductor.journal)
    try:
        rid = journal.unfinished_round()
        if rid is None:
            print(f"no unfinished round in {journal.path}")
            return 0
        journal.set_status(rid, "aborted")
        print(f"round {rid} abandoned (in the journal {journal.path}: no conductor runs)")
        return 0
    finally:
        journal.close()
