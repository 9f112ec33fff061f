"""``poker-router``: a Zenoh router in a Python session; services on other machines connect to it."""
from __future__ import annotations

import logging
import sys
from dataclasses import replace
from pathlib import Path

from .cli import common_parser, config_from_args, setup_logging, wait_for_stop
import zenoh

from .config import ZenohConfig, ZenohMode
from .errors import ConfigError, PokerError
from .zservice import open_session


def router_settings(zenoh_settings: ZenohConfig, listen: tuple[str, ...]) -> ZenohConfig:
    """The router's own Zenoh settings: router mode, listening on ``listen``."""
    return replace(zenoh_settings, mode=ZenohMode.ROUTER, listen=listen)


def router_sections(acl: str) -> dict[str, str]:
    """The router's access-control section from its file (``router.acl``), if it has one."""
    if not acl:
        return {}
    path = Path(acl)
    if not path.is_file():
        raise ConfigError(f"router.acl: file {path} not found (make it with 'poker-certs acl')")
    return {"access_control": path.read_text()}


def main(argv=None) -> int:
    parser = common_parser("poker-router", "Zenoh router for the poker cell (no zenohd needed).")
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        config = config_from_args(args)
        settings = router_settings(config.zenoh, tuple(args.listen) or config.router.listen)
        with open_session(settings, router_sections(config.router.acl)):
            logging.getLogger("poker.router").info("router listening on %s", ", ".join(settings.listen))
            print(f"poker-router listening on {', '.join(settings.listen)}", flush=True)
            wait_for_stop()
    except (PokerError, zenoh.ZError) as exc:
        print(f"poker-router: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
