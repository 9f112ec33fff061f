"""What every console script shares: the common options, config overrides, and a run loop
that stops cleanly on Ctrl-C or SIGTERM."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from contextlib import ExitStack
from dataclasses import replace
from typing import Callable, Protocol, Sequence

import zenoh

from .config import CellConfig, ZenohMode, endpoint_error, load_config
from .errors import PokerError
from .zservice import open_session

class Closeable(Protocol):
    def close(self) -> None: ...


Factory = Callable[[zenoh.Session, CellConfig], Closeable]


def endpoint(text: str) -> str:
    """An argparse type: a Zenoh endpoint, or a usage error saying what is wrong with it."""
    error = endpoint_error(text)
    if error:
        raise argparse.ArgumentTypeError(error)
    return text


def common_parser(prog: str, description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", help="cell config file (TOML); default: the simulated cell")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--mode", choices=[m.value for m in ZenohMode], help="Zenoh mode")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def config_from_args(args: argparse.Namespace) -> CellConfig:
    """Load the config file and apply the command line's Zenoh overrides."""
    config = load_config(args.config)
    zenoh_settings = config.zenoh
    if args.mode:
        zenoh_settings = replace(zenoh_settings, mode=ZenohMode(args.mode))
    if args.connect:
        zenoh_settings = replace(zenoh_settings, connect=tuple(args.connect))
    if args.listen:
        zenoh_settings = replace(zenoh_settings, listen=tuple(args.listen))
    return replace(config, zenoh=zenoh_settings)


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def wait_for_stop(stop: threading.Event | None = None) -> None:
    """Block until SIGINT or SIGTERM (or ``stop`` is set). A second signal while the caller shuts
    down is ignored, so a clean stop is never cut into a traceback."""
    stop = stop or threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):
        pass
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def service_or_command(argv: Sequence[str] | None, commands: Sequence[str], serve: Callable[[list], int],
                       command: Callable[[list], int], usage: str) -> int:
    """The entry of a script that is a service with commands of its own: ``[serve] [options]``
    runs the service, ``COMMAND ...`` the command; ``--help`` lists the commands, then the
    service's options."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in commands:
        return command(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(usage.strip() + "\n")
    return serve(argv[1:] if argv[:1] == ["serve"] else argv)


def warn_if_alone(prog: str, config: CellConfig) -> None:
    """Say so when a service has nothing to reach and nothing can reach it."""
    z = config.zenoh
    if not (z.connect or z.listen or z.multicast_scouting or z.config_file) and z.mode is not ZenohMode.ROUTER:
        print(f"{prog}: nothing to reach: no --connect endpoint, no --listen, multicast scouting off; "
              f"give --connect tcp/ROUTER-HOST:7447 (poker-router) or run the cell with poker-robot up",
              file=sys.stderr, flush=True)


def run_service(prog: str, description: str, make: Factory, argv: Sequence[str] | None = None) -> int:
    """The body of every service script: parse, load config, open a session, build the service
    with ``make(session, config)``, wait for Ctrl-C or SIGTERM, close it, close the session."""
    args = common_parser(prog, description).parse_args(argv)
    setup_logging(args.verbose)
    try:
        config = config_from_args(args)
        warn_if_alone(prog, config)
        with ExitStack() as stack:
            session = stack.enter_context(open_session(config.zenoh))
            stack.callback(make(session, config).close)
            logging.getLogger(f"poker.{prog}").info("%s running on %s (Ctrl-C to stop)", prog, config.prefix)
            wait_for_stop()
    except (PokerError, zenoh.ZError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 0
