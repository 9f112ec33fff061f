"""The twin's Zenoh face: ``{prefix}/sim/@cmd/deal``, ``{prefix}/sim/@cmd/render`` (a JPEG),
``{prefix}/sim/@cmd/mishap`` (the next pick or carry goes wrong), ``{prefix}/sim/@cmd/hand`` (a
person's hand moves a card) and ``{prefix}/sim/state`` (where every card is). Hosted by ``poker-sim`` alone, or by the arm
service when ``arm.backend = "sim"``."""
from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import zenoh

from services.core.poses import pose_to_matrix
from services.core.cards import parse_card, parse_cards
from services.core.config import CellConfig, Seed
from services.core.errors import BadRequest
from services.core.zservice import Binary, Service
from .twin import Twin


@dataclass(frozen=True)
class DealRequest:
    cards: tuple[str, ...] | None = None
    seed: Seed | None = None

    def check(self) -> None:
        if (self.cards is None) == (self.seed is None):
            raise ValueError("give either 'cards' (13 cards) or 'seed'")


@dataclass(frozen=True)
class RenderRequest:
    pose: tuple[float, float, float, float, float, float] | None = None  # a camera pose; default: eye-in-hand
    size: float = 1.0  # a share of the camera's width and height: a smaller, cheaper picture (a stream's frame)

    def check(self) -> None:
        if not 0.05 <= self.size <= 1.0:
            raise ValueError(f"size: expected 0.05 .. 1 (a share of the camera's width and height), got {self.size}")


@dataclass(frozen=True)
class MishapRequest:
    kind: str  # sim.twin.MISHAPS


@dataclass(frozen=True)
class HandRequest:
    """A person's hand: ``card`` into rack slot ``slot``, or laid face down at ``at`` (x, y, yaw deg)."""

    card: str
    slot: int | None = None
    at: tuple[float, float, float] | None = None

    def check(self) -> None:
        if (self.slot is None) == (self.at is None):
            raise ValueError("give either 'slot' (a rack slot) or 'at' [x, y, yaw] (on the table, face down)")
        if self.slot is not None and not 0 <= self.slot < 13:
            raise ValueError(f"slot {self.slot} is not a rack slot 0..12")


class SimService:
    def __init__(self, session: zenoh.Session, config: CellConfig, twin: Twin):
        self.twin = twin
        self.config = config
        self._refreshing = threading.Lock()
        self.service = Service(session, config.prefix, "sim", twin.state())
        self.service.command("deal", self.deal, DealRequest)
        self.service.command("render", self.render, RenderRequest)
        self.service.command("mishap", self.mishap, MishapRequest)
        self.service.command("hand", self.hand, HandRequest)

    def refresh(self) -> None:
        """Publish the twin's state (called after anything that may have moved a card), made and
        published under one lock: a state read earlier on another thread never lands last."""
        with self._refreshing:
            self.service.update_state(**self.twin.state())

    def deal(self, request: DealRequest) -> dict:
        cards = parse_cards(request.cards, count=13) if request.cards is not None else None
        dealt = self.twin.deal(cards, seed=request.seed)
        self.refresh()
        return {"dealt": [str(c) for c in dealt]}

    def mishap(self, request: MishapRequest) -> dict:
        self.twin.arm_mishap(request.kind)
        self.refresh()
        return {"armed": sorted(self.twin.mishaps)}

    def hand(self, request: HandRequest) -> dict:
        card = parse_card(request.card)
        if card not in self.twin.cards:
            raise BadRequest(f"{card} is not dealt")
        where = self.twin.hand(card, request.slot, request.at)
        self.refresh()
        return {"card": str(card), **where}

    def render(self, request: RenderRequest) -> Binary:
        camera = pose_to_matrix(request.pose) if request.pose is not None else None
        image = self.twin.render(camera, request.size)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.config.camera.jpeg_quality])
        if not ok:
            raise BadRequest("the render could not be encoded")
        h, w = image.shape[:2]
        return Binary(jpeg.tobytes(), "image/jpeg", {"width": w, "height": h, "source": "twin"})

    def close(self) -> None:
        self.service.close()
