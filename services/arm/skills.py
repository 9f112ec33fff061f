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


# TMflow's blend percentage: a via point is passed without stopping; an approach or retreat point
# (straight in front of a card or above it) is rounded off less, so the cup still meets the card
# along its approach; a move into a contact, and a move before a grip, never blend
BLEND_VIA = 100
BLEND_APPROACH = 80


@dataclass(frozen=True)
class Move:
    target: np.ndarray  # TCP 4x4, mm
    label: str
    blend: int = 0  # % (TMflow's blend) into the next move; the controller ignores it before a grip


@dataclass(frozen=True)
class Grip:
    closed: bool
    expect: str | None = None  # "picked" or "released": what the sucker must report
    label: str = ""
    to: str | None = None  # where a released card must land: "rack" or "play"
    single: bool = False  # a pick that must take one card only ("picked A and B" is a double pick)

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
    return Move(pose_to_matrix(pose), label, BLEND_VIA)


def _suck(approach: np.ndarray, touch: np.ndarray, where: str) -> list[Step]:
    """Squeeze the ball, touch the card, release the ball: the card is sucked to the cup."""
    return [Grip(True, label="squeeze the suction ball"),
            Move(approach, f"in front of {where}", BLEND_APPROACH),
            Move(touch, f"touch the card in {where}"),
            Grip(False, expect="picked", label="release the ball: suck the card")]


def _let_go(at: np.ndarray, away: np.ndarray, where: str, to: str) -> list[Step]:
    """Squeeze at the target so the card drops there, step away, open clear of the card."""
    return [Move(at, f"onto {where}"),
            Grip(True, expect="released", to=to, label=f"squeeze: the card drops onto {where}"),
            Move(away, f"away from {where}"),
            Grip(False, label="open, clear of the card")]


def get_card(g: Geometry, slot: int, stack: int) -> list[Step]:
    """Squeeze, go to the box, touch the top card, release to suck, shake, carry it to the rack
    slot through the middle position, grip-release to drop it, step back."""
    touch = g.box_touch(stack)
    above = raised(touch, g.config.approach_mm)
    shake_at = raised(touch, 12.0)
    dx = touch[:3, 0] * 6.0
    squeeze, *suck = _suck(above, touch, "the get-card box")
    return [
        squeeze,
        _via(g.config.middle_pose, "middle position"),
        *suck,
        Move(shake_at, "lift a little"),
        Move(_shifted(shake_at, dx), "shake"),
        Move(_shifted(shake_at, -dx), "shake"),
        Move(above, "above the get-card box", BLEND_APPROACH),
        *carry_to_rack(g, slot),
    ]


def overview(g: Geometry) -> list[Step]:
    """To the pose whose photo shows the whole deal area (cell.deal = "table")."""
    return [_via(g.config.overview_pose, "overview pose")]


def take_loose(g: Geometry, slot: int, x: float, y: float, yaw_deg: float) -> list[Step]:
    """Squeeze, come down over the loose card at (x, y) with the wrist turned to its yaw, press
    on it and release to suck it (one card only), lift it straight up, carry it to rack slot
    ``slot`` through the middle position as get-card does."""
    touch = g.loose_touch(x, y, yaw_deg)
    above = raised(touch, g.config.approach_mm)
    return [
        Grip(True, label="squeeze the suction ball"),
        Move(above, "above the loose card", BLEND_APPROACH),
        Move(touch, "press on the loose card"),
        Grip(False, expect="picked", single=True, label="release the ball: suck the card"),
        Move(above, "lift the card", BLEND_APPROACH),
        *carry_to_rack(g, slot),
    ]


def carry_to_rack(g: Geometry, slot: int) -> list[Step]:
    """The card on the cup through the middle position into rack slot ``slot`` (get-card's end)."""
    place = g.slot_touch(slot)
    return [
        _via(g.config.middle_pose, "middle position"),
        Move(backed_off(place, g.config.approach_mm), f"in front of rack slot {slot}", BLEND_APPROACH),
        *_let_go(place, backed_off(place, g.config.approach_mm), f"rack slot {slot}", "rack"),
    ]


def play_card(g: Geometry, slot: int, place: str, index: int) -> list[Step]:
    """Squeeze, touch the card in the rack perpendicular to it, suck, carry it to the play place
    through the middle position, release it there."""
    touch = g.slot_touch(slot)
    out = backed_off(touch, g.config.approach_mm)
    return [
        *_suck(out, touch, f"rack slot {slot}"),
        Move(out, f"out of rack slot {slot}", BLEND_APPROACH),
        *carry_to_play(g, place, index),
    ]


def carry_to_play(g: Geometry, place: str, index: int) -> list[Step]:
    """The card on the cup through the middle position onto ``place`` ``index`` (play-card's end)."""
    put = g.place_touch(place, index)
    return [
        _via(g.config.middle_pose, "middle position"),
        Move(raised(put, g.config.approach_mm), f"above {place} {index}", BLEND_APPROACH),
        *_let_go(put, raised(put, g.config.approach_mm), f"{place} {index}", "play"),
    ]


def _shifted(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += delta
    return out
