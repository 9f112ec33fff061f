"""Enrolling the cell's own deck with the cell itself (``poker-robot enrol``): the person puts four
known sets of 13 cards into the get-card box, one set at a time; the robot racks each set,
photographs it from the photo pose, plays the cards out of the rack, and each card's face is cut
from the rack photo with the cell geometry. The board hides the lower part of every card, so a
face is its visible upper half and that half turned round (the lower index is the upper one
turned round). The faces become a deck folder (:func:`services.core.decks.write_deck`), the four
rack photos beside them (``rack-photos/set-K.jpg``: what the faces came from, and the check photo
a model fine-tuned on the deck must read before the detector takes it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from services.core.cards import Card, full_deck
from services.core.cell import CARD_H, CARD_W, PLACES, PLACE_SIZES, Geometry
from services.core.config import CellConfig
from services.core.decks import FACE_PX, rectify, write_deck
from services.core.errors import NotReady
from services.core.images import decode_image
from services.core.zservice import Binary, Client

SETS = tuple(tuple(full_deck()[k * 13:(k + 1) * 13]) for k in range(4))  # the order the person is asked for


def set_instructions(k: int) -> str:
    cards = SETS[k]
    return (f"set {k + 1} of 4: put these 13 cards face down in the get-card box, first at the bottom, "
            f"last on top: {' '.join(map(str, cards))}")


def face_from_rack(photo: np.ndarray, geometry: Geometry, config: CellConfig, slot: int) -> np.ndarray:
    """The face of the card in ``slot`` (FACE_PX), from a photo taken at the photo pose."""
    T = geometry.slot_card(slot)
    half = np.array([[-CARD_W / 2, CARD_H / 2, 0], [CARD_W / 2, CARD_H / 2, 0], [CARD_W / 2, 0, 0],
                     [-CARD_W / 2, 0, 0]])  # the upper half, above the board
    intrinsics = config.camera.intrinsics
    scale = np.array([photo.shape[1] / intrinsics.width, photo.shape[0] / intrinsics.height])
    quad = geometry.project(half @ T[:3, :3].T + T[:3, 3], intrinsics) * scale - 0.5
    w, h = FACE_PX
    top = rectify(photo, quad, (w, h // 2))
    return np.vstack([top, cv2.rotate(top, cv2.ROTATE_180)])


def _play_out(client: Client) -> None:
    """Empty the rack onto the play places, as a round would."""
    slot = 0
    for place in PLACES:
        for index in range(PLACE_SIZES[place]):
            client.call("arm", "play_card", {"slot": slot, "place": place, "index": index}, timeout=60)
            slot += 1


def enrol_cell(client: Client, config: CellConfig, out: Path, on_twin: bool,
               wait_for_person: Callable[[str], None] = input, log=print) -> Path:
    """Rack, photograph and cut the four sets; write the deck folder ``out``."""
    geometry = Geometry(config.cell)
    faces: dict[str, tuple[np.ndarray, dict]] = {}
    photos: list[np.ndarray] = []
    for k, cards in enumerate(SETS):
        log(set_instructions(k))
        if on_twin:
            client.call("sim", "deal", {"cards": [str(c) for c in cards]}, timeout=30)
        else:
            wait_for_person("press Enter when they are in the box ")
        for slot in range(13):
            client.call("arm", "get_card", {"slot": slot}, timeout=60)
        client.call("arm", "photo_pose", {}, timeout=60)
        frame = client.call("camera", "capture", timeout=30)
        if not isinstance(frame, Binary):
            raise NotReady("the camera did not answer with a photo")
        photo = decode_image(frame.data, 16 * config.camera.intrinsics.width * config.camera.intrinsics.height)
        photos.append(photo)
        for slot in range(13):
            card: Card = cards[12 - slot]  # the top card of the box goes to slot 0
            faces[str(card)] = (face_from_rack(photo, geometry, config, slot), {"set": k + 1, "slot": slot})
        _play_out(client)
        log(f"set {k + 1}: racked, photographed and played out; take the cards off the table")
    deck = write_deck(faces, out, "the cell's own rack photos (poker-robot enrol)")
    for k, photo in enumerate(photos):  # the photos the faces came from, and a check photo for a new model
        rack_photo_path(deck, k).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(rack_photo_path(deck, k)), photo, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return deck


def rack_photo_path(deck: Path, k: int) -> Path:
    return deck / "rack-photos" / f"set-{k + 1}.jpg"
