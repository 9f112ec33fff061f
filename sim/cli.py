"""``poker-sim``: hosts the twin alone (its Zenoh face), and with ``arm.backend = "modbus"``
also the TM controller emulator that drives it."""
from __future__ import annotations

import sys
from contextlib import ExitStack

import zenoh

from services.core.cli import run_service
from services.core.config import ArmBackend, CellConfig


def start(session: zenoh.Session, config: CellConfig, stack: ExitStack) -> None:
    from .service import SimService
    from .twin import Twin

    twin = Twin(config)
    stack.callback(twin.close)
    sim = SimService(session, config, twin)
    stack.callback(sim.close)
    if config.arm.backend is ArmBackend.MODBUS:
        from .emulator import start_emulator

        emulator = start_emulator(config, twin, on_change=sim.refresh)
        stack.callback(emulator.close)


def main(argv=None) -> int:
    return run_service("poker-sim", "PyBullet twin of the poker cell", start, argv)


if __name__ == "__main__":
    sys.exit(main())
