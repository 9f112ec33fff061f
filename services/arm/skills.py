"""The paper's skills as plans: lists of moves and gripper steps built from the cell geometry.
Pure functions; they import no simulator, no Modbus, no Zenoh. The controller validates a whole
plan against the safety envelope before its first motion, then runs it step by step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.core.cell import Geometry
from services.core.config import Pose
from services.core.poses import pose_to_matrix


@dataclass(frozen=True)
class Move:
    target: np.ndarray  # TCP 4x4, mm
    label: str


@dataclass(frozen=True)
class Grip:
    closed: bool
    expect: str | None = None  # "picked" or "released": what the sucker must report
    label: str = ""
    to: str | None = None  # where a released card must land: "rack" or "play"

    def satisfied_by(self, seen: str) -> bool:
        return seen.startswith(self.expect or "") and (self.to is None or seen.endswith(f" to {self.to}"))


Step = Move | Grip


def backed_off(T: np.ndarray, mm: float) -> np.ndarray:
    """``T`` moved back ``mm`` against its own tool z (away from what the cup points at)."""
    out = T.copy()
    out[:3, 3] -= T[:3, 2] * mm
    return out


def raised(T: np.ndarray, mm: float) -> np.ndarray:
    out = T.copy()
    out[2, 3] += mm
    return out


def _via(pose: Pose, label: str) -> Move:
    return Move(pose_to_matrix(pose), label)


def get_card(g: Geometry, slot: int, stack: int) -> list[Step]:
    """Squeeze, go to the box, touch the top card, release to suck, shake, carry it to the rack
    slot through the middle position, grip-release to drop it, step back."""
    touch = g.box_touch(stack)
    above = raised(touch, g.config.approach_mm)
    shake_at = raised(touch, 12.0)
    dx = touch[:3, 0] * 6.0
    place = g.slot_touch(slot)
    return [
        Grip(True, label="squeeze the suction ball"),
        _via(g.config.middle_pose, "middle position"),
        Move(above, "above the get-card box"),
        Move(touch, "touch the top card"),
        Grip(False, expect="picked", label="release the ball: suck the card"),
        Move(shake_at, "lift a little"),
        Move(_shifted(shake_at, dx), "shake"),
        Move(_shifted(shake_at, -dx), "shake"),
        Move(above, "above the get-card box"),
        _via(g.config.middle_pose, "middle position"),
        Move(backed_off(place, g.config.approach_mm), f"in front of rack slot {slot}"),
        Move(place, f"into rack slot {slot}"),
        Grip(True, expect="released", to="rack", label="squeeze: the card drops into the slot"),
        Move(backed_off(place, g.config.approach_mm), f"back from rack slot {slot}"),
        Grip(False, label="open, clear of the card"),
    ]


def play_card(g: Geometry, slot: int, place: str, index: int) -> list[Step]:
    """Squeeze, touch the card in the rack perpendicular to it, suck, carry it to the play place
    through the middle position, release it there."""
    touch = g.slot_touch(slot)
    put = g.place_touch(place, index)
    return [
        Grip(True, label="squeeze the suction ball"),
        Move(backed_off(touch, g.config.approach_mm), f"in front of rack slot {slot}"),
        Move(touch, f"touch the card in slot {slot}"),
        Grip(False, expect="picked", label="release the ball: suck the card"),
        Move(backed_off(touch, g.config.approach_mm), f"out of rack slot {slot}"),
        _via(g.config.middle_pose, "middle position"),
        Move(raised(put, g.config.approach_mm), f"above {place} {index}"),
        Move(put, f"onto {place} {index}"),
        Grip(True, expect="released", to="play", label="squeeze: the card is let go"),
        Move(raised(put, g.config.approach_mm), f"above {place} {index}"),
        Grip(False, label="open, clear of the card"),
    ]


def _shifted(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += delta
    return out
