"""Faults: ``kill -9`` of each service at three moments of a round, on a cell under
``poker-robot up`` (the twin, every service its own process), and what became of the round.

    python bench/bench_faults.py [--rounds N] [--services arm,conductor,...] [--time-scale S] [--modbus]

With ``--modbus`` the arm drives the twin through the TM controller emulator (``poker-sim``), as
it would a real TM5-900: an arm killed in the middle of a skill then asks a person.

Moments: ``get`` (the 5th get-card, its card on the sucker), ``read`` (the photo or the read of the
rack), ``play`` (the 4th play-card, its card on the sucker). ``up`` starts the killed service again; a round that
then waits for a person (or pauses for more than HOLD_S) counts as having asked one, and is
aborted. Per service and moment it prints: rounds finished, cards lost (a card the twin holds
elsewhere than the conductor's bookkeeping, the card a hold names aside: must be 0), skills run
twice (a card picked up more often than its moves: must be 0), rounds that asked a person.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from services.core.config import ZenohConfig, ZenohMode  # noqa: E402
from services.core.errors import PokerError  # noqa: E402
from services.core.zservice import Client, open_session, wait_until  # noqa: E402
from services.detector.inference import SHIPPED_DECKS_RACK_MODEL  # noqa: E402

SERVICES = ("arm", "camera", "detector", "strategy", "conductor", "router")
MOMENTS = {  # (the conductor's state, whether a card is on the sucker) -> now
    "get": lambda s, cup: s["phase"] == "getting" and sum(c["where"] == "rack" for c in s["cards"]) >= 4 and cup(),
    "read": lambda s, cup: s["phase"] in ("photo", "detecting") and all(c["where"] == "rack" for c in s["cards"]),
    "play": lambda s, cup: s["phase"] == "playing" and sum(c["where"] == "play" for c in s["cards"]) >= 3 and cup(),
}
HOLD_S = 20.0  # a pause this long is a round waiting for someone
ROUND_S = 180.0
PICKS = {"box": 0, "rack": 1, "cup": 1, "play": 2}  # the pick-ups a card has had, where it lies


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cell:
    """``poker-robot up`` on ports of its own, its output read for the children's pids."""

    def __init__(self, folder: Path, time_scale: float, modbus: bool):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.world = folder / "journal.sqlite.twin.json"  # where the twin in the arm keeps its world
        config = folder / "cell.toml"
        port = free_port()
        arm = (f'[arm]\nbackend = "modbus"\n[arm.modbus]\nport = {port}\nheartbeat_s = 0.2\n' if modbus else "")
        config.write_text(f'table = "t1"\n[zenoh]\nmode = "client"\n[detector]\nmodel = "{SHIPPED_DECKS_RACK_MODEL}"\n'
                          f'annotated_dir = "{folder / "det"}"\n[conductor]\njournal = "{folder / "journal.sqlite"}"\n'
                          f'out_dir = "{folder / "run"}"\n{arm}[sim]\ntime_scale = {time_scale}\n'
                          f'emulator_time_scale = {time_scale}\nemulator_listen = ["127.0.0.1", {port}]\n'
                          f'[view]\nport = {free_port()}\n')
        self.proc = subprocess.Popen(["poker-robot", "up", "--config", str(config), "--listen", self.endpoint],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.pids: dict[str, int] = {}
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.wait(180):
            self.stop()
            raise PokerError("poker-robot up did not say 'all services running' within 180 s")

    def _read(self) -> None:
        for line in self.proc.stdout:
            found = re.search(r"started poker-(\w+) \(pid (\d+)\)", line)
            if found:
                self.pids[found[1]] = int(found[2])
            if "all services running" in line or "listening again" in line:
                self.ready.set()

    def sucker(self, client: Client) -> bool:
        """Whether a card is on the sucker: from the kept world of the twin in the arm (written at
        every motion), or the state of the twin behind the TM emulator (published at every one)."""
        try:
            if self.world.exists():
                return json.loads(self.world.read_text())["attached"] is not None
            return client.state("sim")["attached"] is not None
        except (PokerError, ValueError, OSError):
            return False

    def kill(self, service: str) -> None:
        pid = self.pids[service]
        self.ready.clear()
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if service == "router":
            self.ready.wait(60)
        else:
            wait_until(lambda: self.pids[service] != pid, 30, 0.05)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def conductor(client: Client) -> dict | None:
    try:
        return client.state("conductor")
    except PokerError:
        return None


def one_round(cell: Cell, client: Client, service: str, moment: str, seed: int) -> dict:
    """Start a round, kill ``service`` at ``moment``, follow the round to its end."""
    rid = client.call("conductor", "start", {"seed": seed}, timeout=10)["round"]
    now = MOMENTS[moment]
    hit = wait_until(lambda: (lambda s: s is not None and now(s, lambda: cell.sucker(client)))(conductor(client)),
                     120, 0.002)
    if hit:
        cell.kill(service)
    asked, held_since, state = False, None, None
    deadline = time.monotonic() + ROUND_S
    while time.monotonic() < deadline:
        state = conductor(client)
        if state is None or state["round"] != rid:
            time.sleep(0.1)
            continue
        if state["phase"] in ("done", "aborted", "failed") and (state["phase"] != "done" or "report" in state):
            break
        waiting = state["phase"] in ("waiting_for_person", "stale", "confirming") or state["phase"] == "paused"
        held_since = (held_since or time.monotonic()) if waiting else None
        if waiting and (state["phase"] != "paused" or time.monotonic() - held_since > HOLD_S):
            asked = True
            named = state["hold"]["reason"] if state.get("hold") else ""
            _abort(client)
            state = {**(conductor(client) or state), "named": named}
            break
        time.sleep(0.1)
    return outcome(client, state, asked, hit)


def _abort(client: Client) -> None:
    try:
        client.call("conductor", "abort", timeout=10)
    except PokerError:
        pass
    wait_until(lambda: (conductor(client) or {}).get("phase") == "aborted", 30, 0.1)


def outcome(client: Client, state: dict, asked: bool, hit: bool) -> dict:
    world = client.state("sim")
    named = (state or {}).get("named", "")
    lost = twice = 0
    for entry in (state or {}).get("cards", []):
        card = entry["card"]
        if card is None:
            continue
        where = world["cards"].get(card, {"where": "nowhere"})
        book = {k: v for k, v in entry.items() if k != "card" and (k != "slot" or entry["where"] == "rack")}
        if where != book and card not in named and not (where["where"] == "box" and entry["where"] == "box"):
            lost += 1
        twice += max(0, world["picks"].get(card, 0) - PICKS.get(entry["where"], 0) - (card in named))
    finished = state is not None and state["phase"] == "done"
    return {"finished": finished, "lost": lost, "twice": twice, "asked": asked, "hit": hit}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=1, help="rounds per service and moment")
    parser.add_argument("--services", default=",".join(SERVICES))
    parser.add_argument("--time-scale", type=float, default=0.05, help="the twin's wall seconds per robot second")
    parser.add_argument("--modbus", action="store_true", help="the arm over Modbus/TCP to the TM emulator")
    args = parser.parse_args(argv)
    services = [s for s in args.services.split(",") if s]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as folder:
        cell = Cell(Path(folder), args.time_scale, args.modbus)
        started = time.monotonic()
        try:
            with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(cell.endpoint,))) as session:
                client = Client(session, "poker/t1")
                wait_until(lambda: all(client.alive(s) for s in ("arm", "sim", "conductor")), 60)
                seed = 100
                for service in services:
                    for moment in MOMENTS:
                        results = []
                        for _ in range(args.rounds):
                            seed += 1
                            results.append(one_round(cell, client, service, moment, seed))
                        rows.append((service, moment, results))
                        print_row(service, moment, results)
        finally:
            cell.stop()
        print(f"{len(rows) * args.rounds} rounds in {time.monotonic() - started:.0f} s (time scale {args.time_scale}, "
              f"{'Modbus to the TM emulator' if args.modbus else 'the twin in the arm'})")
    bad = sum(r["lost"] + r["twice"] for _, _, results in rows for r in results)
    return 0 if bad == 0 else 1


def print_row(service: str, moment: str, results: list[dict]) -> None:
    if not hasattr(print_row, "header"):
        print_row.header = True
        print(f"{'service':<10} {'moment':<6} {'rounds':>6} {'finished':>8} {'cards lost':>10} {'run twice':>9} "
              f"{'asked a person':>14} {'killed':>6}")
    n = len(results)
    print(f"{service:<10} {moment:<6} {n:>6} {sum(r['finished'] for r in results):>8} "
          f"{sum(r['lost'] for r in results):>10} {sum(r['twice'] for r in results):>9} "
          f"{sum(r['asked'] for r in results):>14} {sum(r['hit'] for r in results):>6}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
