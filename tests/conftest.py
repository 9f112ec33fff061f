"""Shared fixtures: real Zenoh sessions on 127.0.0.1, multicast scouting off."""
from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

from services.core.config import ZenohConfig, ZenohMode
from services.core.zservice import open_session

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router_endpoint():
    """A Python Zenoh router on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,))):
        yield endpoint


@pytest.fixture
def sessions(router_endpoint):
    """A factory of client sessions connected to the router, all closed at the end."""
    opened = []

    def make():
        session = open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(router_endpoint,)))
        opened.append(session)
        return session

    yield make
    for session in reversed(opened):
        session.close()


def python_command(*args: str) -> list[str]:
    return [sys.executable, *args]


def twin_rack_photo(seed: int, nudge=(0, 0, 0, 0, 0, 0), deck=None, racked: int = 13):
    """A photo of a seeded deal filled into the twin's rack (its first ``racked`` cards, into
    slots 0..), from the photo pose shifted by ``nudge``; returns (BGR photo, the cards by slot)."""
    from services.core.config import CellConfig
    from sim.photos import nudged_camera
    from sim.twin import Twin

    twin = Twin(CellConfig())
    try:
        cards = twin.deal(seed=seed, deck=deck)
        twin.fill_rack(cards[:racked])
        return twin.render(nudged_camera(twin.geometry, list(nudge))), cards[:racked]
    finally:
        twin.close()
