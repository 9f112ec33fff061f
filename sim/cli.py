"""``poker-sim``: hosts the twin alone (its Zenoh face), and with ``arm.backend = "modbus"``
also the TM controller emulator that drives it."""
from __future__ import annotations

import sys
from contextlib import ExitStack

import zenoh

from services.core.cli import run_service
from services.core.config import ArmBackend, CellConfig


def host(session: zenoh.Session, config: CellConfig) -> ExitStack:
    """The twin, its Zenoh face and (for the Modbus backend) the emulator; closed together."""
    from .service import SimService
    from .twin import Twin

    stack = ExitStack()
    twin = Twin(config)
    stack.callback(twin.close)
    sim = SimService(session, config, twin)
    stack.callback(sim.close)
    if config.arm.backend is ArmBackend.MODBUS:
        from .emulator import ControllerEmulator

        stack.callback(ControllerEmulator(config, twin, on_change=sim.refresh).close)
    return stack


def main(argv=None) -> int:
    return run_service("poker-sim", "PyBullet twin of the poker cell", host, argv)


if __name__ == "__main__":
    sys.exit(main())
