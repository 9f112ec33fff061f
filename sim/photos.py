"""Labelled rack photos from the twin: random deals from random decks placed in the rack as real
cards sit (shifted and turned a little), photographed from the photo pose (nudged as a real arm
repeats it) under random light and optics (:mod:`services.core.optics`), with a box around every
visible upper corner index. For the detector's fine-tuning and for its read-rate figures."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from services.core.poses import pose_to_matrix
from services.core.cards import DETECTOR_CLASSES, full_deck
from services.core.cell import CARD_H, CARD_W, Geometry
from services.core.config import CellConfig
from services.core import optics
from services.core.datasets import contact_sheet, write_data_yaml, write_labels
from services.core.decks import Deck
from .twin import Twin

MODEL_SIZE = (640, 480)


def nudged_camera(geometry: Geometry, offset) -> np.ndarray:
    """The camera frame with the TCP at the photo pose shifted by ``offset`` (mm, deg)."""
    pose = np.array(geometry.config.photo_pose) + np.asarray(offset, float)
    return geometry.camera_frame(pose_to_matrix(pose))


def index_boxes(twin: Twin, cards, camera: np.ndarray, deck: Deck, scale: float) -> list[tuple[int, list[float]]]:
    """(class, x1 y1 x2 y2) of every rack card's upper-left index, in photo pixels times ``scale``."""
    g = twin.geometry
    boxes = []
    for card in cards:
        x1, y1, x2, y2 = deck.index_box_fraction(card)
        corners = [(x, y) for x in (x1, x2) for y in (y1, y2)]
        T = twin.cards[card].pose
        points = [T[:3, :3] @ np.array([(x - 0.5) * CARD_W, (0.5 - y) * CARD_H, 0.0]) + T[:3, 3] for x, y in corners]
        pixels = g.project(np.array(points), twin.intrinsics, camera) * scale
        boxes.append((DETECTOR_CLASSES.index(str(card)), [*pixels.min(0), *pixels.max(0)]))
    return boxes


def rack_photo(twin: Twin, rng: np.random.Generator, decks: tuple[Deck, ...], light: bool = True):
    """Deal from one of ``decks``, fill the rack, take a nudged photo (under random light and
    optics with ``light``); returns (photo, cards by slot, boxes, deck)."""
    deck = decks[int(rng.integers(len(decks)))]
    deck_cards = full_deck()
    cards = [deck_cards[int(i)] for i in rng.permutation(52)[:13]]
    twin.deal(cards, deck=deck)
    twin.fill_rack(cards, rng)
    offset = [*rng.uniform(-8, 8, 3), *rng.uniform(-1.5, 1.5, 3)]
    camera = nudged_camera(twin.geometry, offset)
    photo = twin.render(camera)
    if light:
        photo = optics.realistic(rng, photo)
    return photo, cards, index_boxes(twin, cards, camera, deck, 1.0), deck


def write_twin_dataset(out: Path, count: int, seed: int, decks: tuple[Deck, ...], config: CellConfig | None = None,
                       progress: bool = True) -> Path:
    """``count`` labelled twin rack photos at the model's scale as a YOLO-format folder."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    twin = Twin(config or CellConfig())
    rng = np.random.default_rng(seed)
    w, h = MODEL_SIZE
    sheet, deck_of = [], []
    try:
        for i in range(count):
            photo, _, boxes, deck = rack_photo(twin, rng, decks)
            s = np.array([w / photo.shape[1], h / photo.shape[0]] * 2, np.float32)
            small = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA)
            xyxy = np.array([b for _, b in boxes], np.float32) * s
            name = f"rack_{i:05d}"
            write_labels(out, name, small, xyxy, np.array([c for c, _ in boxes]))
            deck_of.append(f"{name}.jpg {deck.name}")
            if len(sheet) < 8:
                sheet.append((small, xyxy, deck.name))
            if progress and (i + 1) % max(1, count // 50) == 0:
                print(f"\rtwin rack photos {i + 1}/{count}", end="", file=sys.stderr, flush=True)
    finally:
        twin.close()
    if progress:
        print(file=sys.stderr)
    (out / "decks.txt").write_text("\n".join(deck_of) + "\n")
    if sheet:
        cv2.imwrite(str(out / "samples.jpg"), contact_sheet(*map(list, zip(*sheet)), columns=2), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return write_data_yaml(out)
