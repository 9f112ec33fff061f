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


def crop_offset(reader, candidates):
    """The registration offset (camera pixels) ``reader``'s second look places every slot's crops
    at: the geometry's places moved onto the detector's ``candidates``, one a corner."""
    from services.detector.corners import registration
    from services.detector.filters import assign_slots, one_per_corner

    corners = one_per_corner(candidates)
    return registration((corners.boxes[:, :2] + corners.boxes[:, 2:]) / 2, assign_slots(corners, reader.slot_pixels),
                        reader.slot_pixels)


def corner_read_parts(reader, photo):
    """What ``reader``'s second look decides a photo's read from: the detector's candidates in the
    rows' bands, their slots, and the corner classifier's [13, 52] probabilities of each slot's
    crops (registered on the detector's boxes, every net)."""
    from services.detector.filters import assign_slots, in_bands

    candidates = in_bands(reader.detect(photo), reader.bands)
    slots = assign_slots(candidates, reader.slot_pixels)
    offset = crop_offset(reader, candidates)
    return candidates, slots, reader.corner_classifier.probabilities([view.crops(photo, offset) for view in reader.views])

