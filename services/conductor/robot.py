"""``poker-robot``: the whole cell.

    poker-robot play [--config FILE] [--seed N] [--out DIR] [--view]
        one process holds a router, the twin and every service, plays one full round on a
        seeded random deal, prints progress per phase, writes DIR/round.json and the pictures;
        exit code 0 only if every card ended in the place its hand says (checked against the
        twin's world where the twin dealt, else against the conductor's bookkeeping only) and the
        final rack photo shows none of the round's cards left in the rack.
        With --view, the operator's page too (its URL printed), kept up after the round until Ctrl-C.
    poker-robot up [--config FILE] [--play --seed N]
        every service and the page as its own OS process, connected through poker-router, and
        supervised: a port in use stops it before anything starts, a child that dies is started
        again (the round goes on from the journal), SIGTERM or Ctrl-C stops every child.
    poker-robot confirm [--read C1 ... C13] | resume | abort | abandon [--config FILE] [--connect ENDPOINT]
        a person's answer to the running round; abandon ends an unfinished one (services/conductor/answer.py).
    poker-robot enrol --out DECK_DIR [--minutes M] [--config FILE] [--connect ENDPOINT]
        teach the cell its deck: four sets of 13 cards racked and photographed (the command says
        which cards, in which order; on the twin it deals them itself), the faces cut from the rack
        photos into a deck folder, the detector and the corner classifier fine-tuned on it within
        M minutes, and the new models loaded into the running detector once they read a rack photo.
        Without --connect it runs its own cell in this process (the config's twin or emulator).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Callable

from services.arm.ops import ops_path
from services.core.config import CellConfig, ZenohConfig, ZenohMode, load_config
from services.core.errors import PokerError
from services.core.zservice import Client, open_session, wait_until
from .answer import answer, phase_printer
from .supervise import Supervisor, emulated

SERVICES = ("arm", "camera", "detector", "strategy", "conductor")
ANSWERS = {"confirm": "approve the hands, say a cut skill's card is in its place, or give the 13 cards",
           "resume": "go on after a pause or a hold", "abort": "end the running round",
           "abandon": "end an unfinished round (in the journal when no conductor runs)"}
DEFAULT_CONFIG = Path("configs/sim.toml")


def _config(path: str | None) -> CellConfig:
    if path:
        return load_config(path)
    return load_config(DEFAULT_CONFIG) if DEFAULT_CONFIG.exists() else CellConfig()


def play_round(client: Client, seed: int | None, timeout_s: float = 1800.0, endpoint: str = "ENDPOINT",
               tick: Callable[[], None] = lambda: None) -> dict:
    """Start a round through the conductor and wait for its end, calling ``tick`` while it runs
    (a conductor restarted meanwhile goes on with it from its journal); return the conductor's state."""
    sub = client.session.declare_subscriber(f"{client.prefix}/conductor/event/phase",
                                            phase_printer(client.prefix, endpoint))
    try:
        if not wait_until(lambda: all(client.alive(s) for s in SERVICES), 60, 0.2):
            missing = [s for s in SERVICES if not client.alive(s)]
            raise PokerError(f"services not up: {', '.join(missing)}")
        rid = client.call("conductor", "start", {"seed": seed}, timeout=10)["round"]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            tick()
            state = _conductor_state(client)
            if state is not None and state["round"] == rid and state["phase"] in ("done", "aborted", "failed") \
                    and (state["phase"] != "done" or state.get("report_round") == rid):  # not the last round's report
                return state
            time.sleep(0.2)
        raise PokerError(f"the round did not finish within {timeout_s:.0f} s")
    finally:
        sub.undeclare()


def _conductor_state(client: Client) -> dict | None:
    """The conductor's state, or None while it (or the router) is being started again."""
    try:
        return client.state("conductor")
    except PokerError:
        return None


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
        lost = f"  (not all measured: {t['robot_s_lost']})" if "robot_s_lost" in t else ""
        print(f"  {phase:<10} wall {t['wall_s']:7.2f} s   robot {t['robot_s']:7.2f} s{lost}")
    check = report["placement_check"]
    print(f"every card in its place: {report['every_card_placed']} (checked against {check['checked']}; "
          f"misplaced: {' '.join(check['misplaced']) or 'none'}; still seen in the final rack photo: "
          f"{' '.join(check.get('left_in_rack', [])) or 'none'}); report: {state['report']}")
    return 0 if report["every_card_placed"] else 1


def play(args) -> int:
    from sim.twin import world_path

    config = _config(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = replace(config, conductor=replace(config.conductor, journal=str(out / "journal.sqlite"), out_dir=str(out)),
                     detector=replace(config.detector, annotated_dir=str(out / "detections")))
    for kept in (Path(config.conductor.journal), ops_path(config), world_path(config)):
        for stale in (kept, Path(f"{kept}-wal"), Path(f"{kept}-shm")):
            stale.unlink(missing_ok=True)  # the twin starts afresh, so must the journal and the arm's ops
    endpoint = args.listen or config.router.listen[0]
    with ExitStack() as stack:
        print(f"router on {endpoint}; starting the twin and the services", flush=True)
        client = start_cell(config, endpoint, stack, SERVICES + (("view",) if args.view else ()))
        if args.view:
            print(f"the page: {config.view.url}", flush=True)
        code = _summary(play_round(client, args.seed, endpoint=endpoint))
        if args.view:
            from services.core.cli import wait_for_stop

            print(f"the page stays at {config.view.url} (Ctrl-C stops)", flush=True)
            wait_for_stop()
        return code


def enrol(args) -> int:
    """``poker-robot enrol``: in a cell of its own (the config's twin or emulator) or a running one."""
    config = _config(args.config)
    with ExitStack() as stack:
        if args.connect:
            session = stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(args.connect,))))
            client = Client(session, config.prefix)
        else:
            client = start_cell(config, args.listen or config.router.listen[0], stack)
        enrol_deck(client, config, Path(args.out), args.minutes, args.model, replay=tuple(args.replay or ()))
        return 0


def enrol_deck(client: Client, config: CellConfig, out: Path, minutes: float, model: str | None = None,
               log=print, **finetune) -> dict:
    """Enrol the cell's deck into ``out``, fine-tune the detector, the corner classifier and the box
    classifier on it (into ``out``-models), and load the three into the running detector with the
    deck's faces (a third reader of the slots); returns the fine-tune's report."""
    from services.detector.finetune import finetune_on_deck, report_lines
    from services.detector.inference import SHIPPED_DECKS_MODEL
    from .enrol import SETS, enrol_cell, rack_photo_path

    if not wait_until(lambda: all(client.alive(s) for s in ("arm", "camera", "detector")), 60, 0.2):
        raise PokerError("the arm, camera and detector services are not all up")
    deck = enrol_cell(client, config, out, on_twin=client.alive("sim"), log=log)
    log(f"enrolled the cell's deck into {deck} (check {deck / 'contact-sheet.png'}); fine-tuning within {minutes:g} min")
    report = finetune_on_deck(model or str(SHIPPED_DECKS_MODEL), str(deck), minutes,
                              str(out.with_name(out.name + "-models")), log=log, **finetune)
    for line in report_lines(report):
        log(line)
    loaded = client.call("detector", "load", {"model": report["rack_onnx"], "corners": report["corners_onnx"],
                                              "boxes": report["boxes_onnx"], "deck": str(deck),
                                              "check_photos": [str(rack_photo_path(deck, k)) for k in range(len(SETS))]},
                         timeout=120)
    log(f"the detector now reads with {loaded['model']}, {loaded['corners']}, {loaded['boxes']} and the faces of "
        f"{loaded['deck']} (checked on the {loaded['checked']} rack photos); to keep them after a restart, set "
        f"detector.model, detector.corners, detector.boxes and detector.deck to these in the cell's config")
    return {**report, "loaded": loaded}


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
    from services.view.service import ViewService
    from .service import ConductorService

    factories = {"arm": ArmService, "camera": CameraService, "detector": DetectorService,
                 "strategy": StrategyService, "conductor": ConductorService, "view": ViewService}
    client_settings = ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))
    for name in services:
        session = stack.enter_context(open_session(client_settings))
        stack.callback(factories[name](session, config).close)


def up(args) -> int:
    """Every service as its own OS process, connected through poker-router, and supervised."""
    config = _config(args.config)
    endpoint = args.listen or config.router.listen[0]
    names = (("sim",) if emulated(config) else ()) + (*SERVICES, "view")
    supervisor = Supervisor(config, args.config, endpoint, names)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        supervisor.start()
        with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))) as session:
            client = Client(session, config.prefix)
            _wait_alive(client, names, supervisor)
            print(f"all services running: {', '.join(names)} (Ctrl-C stops them); the page: {config.view.url}",
                  flush=True)
            if args.play:
                return _summary(play_round(client, args.seed, endpoint=endpoint, tick=supervisor.watch))
            while True:
                supervisor.watch()
                time.sleep(0.2)
    except KeyboardInterrupt:
        if not args.play:
            return 0
        print("interrupted: the round stays unfinished in the journal; `poker-robot up` goes on with it, "
              "`poker-robot abandon` abandons it", file=sys.stderr)
        return 130
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # a second Ctrl-C never cuts the stop short
        supervisor.stop()


def _interrupt(*_) -> None:
    raise KeyboardInterrupt


def _wait_alive(client: Client, names: tuple[str, ...], supervisor: Supervisor, timeout: float = 120.0) -> None:
    """Until every service's liveliness token is there, restarting any that dies meanwhile."""
    deadline = time.monotonic() + timeout
    missing = list(names)
    while missing:
        if time.monotonic() > deadline:
            raise PokerError(f"services not up within {timeout:.0f} s: {', '.join(missing)}")
        supervisor.watch()
        missing = [name for name in missing if not client.alive(name, timeout=0.5)]
        time.sleep(0.1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="poker-robot", description="the Chinese poker robot cell")
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name in ("play", "up"):
        p = sub.add_parser(name)
        p.add_argument("--config", help="cell config (default: configs/sim.toml)")
        p.add_argument("--seed", type=int, default=None,
                       help="seeded random deal on the twin (default: one picked at random, and said)")
        p.add_argument("--listen", help="router endpoint (default: router.listen of the config)")
        p.add_argument("-v", "--verbose", action="store_true")
    for name in ANSWERS:
        p = sub.add_parser(name, help=ANSWERS[name])
        p.add_argument("--config", help="cell config (default: configs/sim.toml)")
        p.add_argument("--connect", help="the cell's router (default: router.listen of the config)")
        if name == "confirm":
            p.add_argument("--read", nargs=13, metavar="CARD", help="the 13 cards in slot order, when asked for them")
    p = sub.add_parser("enrol", help="teach the cell its deck from its own rack photos, fine-tune and load the models")
    p.add_argument("--out", required=True, help="the deck folder to write (the models go beside it, in OUT-models)")
    p.add_argument("--minutes", type=float, default=20.0, help="the fine-tuning's wall-time budget")
    p.add_argument("--model", help="the detector to fine-tune (default: the shipped cards-decks model)")
    p.add_argument("--replay", nargs="+", metavar="DECK",
                   help="more decks to replay in the fine-tune (folders: the decks the model was trained on)")
    p.add_argument("--config", help="cell config (default: configs/sim.toml)")
    p.add_argument("--connect", help="a running cell's router (default: run a cell in this process)")
    p.add_argument("--listen", help="router endpoint of the cell run in this process")
    sub.choices["play"].add_argument("--out", default="runs/latest", help="run folder")
    sub.choices["play"].add_argument("--view", action="store_true", help="serve the operator's page too")
    sub.choices["up"].add_argument("--play", action="store_true", help="play one round, then stop")
    args = parser.parse_args(argv)
    from services.core.cli import setup_logging

    setup_logging(getattr(args, "verbose", False))
    if (args.cmd == "play" or getattr(args, "play", False)) and args.seed is None:
        args.seed = int.from_bytes(os.urandom(2), "big")
        print(f"seed {args.seed} (picked at random; --seed {args.seed} deals the same cards again)", flush=True)
    try:
        if args.cmd in ANSWERS:
            config = _config(args.config)
            return answer(config, args.connect or config.router.listen[0], args.cmd, getattr(args, "read", None))
        return {"play": play, "up": up, "enrol": enrol}[args.cmd](args)
    except PokerError as exc:
        print(f"poker-robot {args.cmd}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
