"""``poker-robot``: the whole cell.

    poker-robot play [--config FILE] [--seed N] [--out DIR]
        one process holds a router, the twin and every service, plays one full round on a
        seeded random deal, prints progress per phase, writes DIR/round.json and the pictures;
        exit code 0 only if every card ended in the place its hand says.
    poker-robot up [--config FILE] [--play --seed N]
        every service as its own OS process, connected through poker-router.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

from services.core.config import CellConfig, ZenohConfig, ZenohMode, load_config
from services.core.errors import PokerError
from services.core.zservice import Client, open_session, wait_until

SERVICES = ("arm", "camera", "detector", "strategy", "conductor")
DEFAULT_CONFIG = Path("configs/sim.toml")


def _config(path: str | None) -> CellConfig:
    if path:
        return load_config(path)
    return load_config(DEFAULT_CONFIG) if DEFAULT_CONFIG.exists() else CellConfig()


def _print_phase(sample) -> None:
    event = json.loads(sample.payload.to_bytes())
    reason = f" ({event['reason']})" if event.get("reason") else ""
    print(f"[{time.strftime('%H:%M:%S')}] round {event['round']}: {event['phase']}{reason}", flush=True)


def play_round(client: Client, seed: int | None, timeout_s: float = 1800.0) -> dict:
    """Start a round through the conductor and wait for its end; return the conductor's state."""
    sub = client.session.declare_subscriber(f"{client.prefix}/conductor/event/phase", _print_phase)
    try:
        if not wait_until(lambda: all(client.alive(s) for s in SERVICES), 60, 0.2):
            missing = [s for s in SERVICES if not client.alive(s)]
            raise PokerError(f"services not up: {', '.join(missing)}")
        client.call("conductor", "start", {"seed": seed}, timeout=10)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            state = client.state("conductor")
            if state["phase"] in ("done", "aborted", "failed") and (state["phase"] != "done" or "report" in state):
                return state
            time.sleep(0.2)
        raise PokerError(f"the round did not finish within {timeout_s:.0f} s")
    finally:
        sub.undeclare()


def _summary(state: dict) -> int:
    if state["phase"] != "done":
        print(f"round ended {state['phase']}: {state.get('last_error')}", file=sys.stderr)
        return 1
    report = json.loads(Path(state["report"]).read_text())
    a = report["arrangement"]
    for row in ("front", "middle", "back"):
        print(f"{row:>6}: {' '.join(a[row]):<20} {a['categories'][row]}")
    print(f"expected points: {a['expected_points']:+.3f}")
    for phase, t in report["timings"].items():
        print(f"  {phase:<10} wall {t['wall_s']:7.2f} s   robot {t['robot_s']:7.2f} s")
    print(f"every card in its place: {report['every_card_placed']}; report: {state['report']}")
    return 0 if report["every_card_placed"] else 1


def play(args) -> int:
    config = _config(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "journal.sqlite"
    for stale in (journal, Path(f"{journal}-wal"), Path(f"{journal}-shm")):
        stale.unlink(missing_ok=True)  # the twin starts afresh, so must the journal
    config = replace(config, conductor=replace(config.conductor, journal=str(journal), out_dir=str(out)),
                     detector=replace(config.detector, annotated_dir=str(out / "detections")))
    endpoint = args.listen or config.router.listen[0]
    with ExitStack() as stack:
        print(f"router on {endpoint}; starting the twin and the services", flush=True)
        client = start_cell(config, endpoint, stack)
        return _summary(play_round(client, args.seed))


def start_cell(config: CellConfig, endpoint: str, stack: ExitStack, services=SERVICES) -> Client:
    """A router on ``endpoint`` and the services, each on its own session, in this process;
    everything is closed by ``stack``. Returns a client on a session of its own."""
    stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,))))
    start_services(config, endpoint, stack, services)
    return Client(stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,)))),
                  config.prefix)


def start_services(config: CellConfig, endpoint: str, stack: ExitStack, services=SERVICES) -> None:
    """The named services, each on its own client session to the router at ``endpoint``."""
    from services.arm.service import ArmService
    from services.camera.service import CameraService
    from services.detector.service import DetectorService
    from services.strategy.service import StrategyService
    from .service import ConductorService

    factories = {"arm": ArmService, "camera": CameraService, "detector": DetectorService,
                 "strategy": StrategyService, "conductor": ConductorService}
    client_settings = ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))
    for name in services:
        session = stack.enter_context(open_session(client_settings))
        stack.callback(factories[name](session, config).close)


def up(args) -> int:
    """Every service as its own OS process, connected through poker-router."""
    config = _config(args.config)
    endpoint = args.listen or config.router.listen[0]
    common = ["--mode", "client", "--connect", endpoint] + (["--config", args.config] if args.config else [])
    procs = [subprocess.Popen(["poker-router", "--listen", endpoint])]
    time.sleep(0.5)
    procs += [subprocess.Popen([f"poker-{name}", *common]) for name in SERVICES]
    try:
        with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))) as session:
            client = Client(session, config.prefix)
            if args.play:
                return _summary(play_round(client, args.seed))
            print("all services running (Ctrl-C stops them)", flush=True)
            from services.core.cli import wait_for_stop

            wait_for_stop()
            return 0
    finally:
        for proc in reversed(procs):
            proc.send_signal(signal.SIGINT)
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="poker-robot", description="the Chinese poker robot cell")
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name in ("play", "up"):
        p = sub.add_parser(name)
        p.add_argument("--config", help="cell config (default: configs/sim.toml)")
        p.add_argument("--seed", type=int, default=None, help="seeded random deal on the twin")
        p.add_argument("--listen", help="router endpoint (default: router.listen of the config)")
        p.add_argument("-v", "--verbose", action="store_true")
    sub.choices["play"].add_argument("--out", default="runs/latest", help="run folder")
    sub.choices["up"].add_argument("--play", action="store_true", help="play one round, then stop")
    args = parser.parse_args(argv)
    from services.core.cli import setup_logging

    setup_logging(args.verbose)
    if args.cmd == "play" and args.seed is None:
        args.seed = int.from_bytes(os.urandom(2), "big")
    try:
        return play(args) if args.cmd == "play" else up(args)
    except PokerError as exc:
        print(f"poker-robot {args.cmd}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
