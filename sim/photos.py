"""Labelled rack photos from the twin: random deals from random decks placed in the rack as real
cards sit (shifted and turned a little), photographed from the photo pose (nudged as a real arm
repeats it) under random light and optics (:mod:`services.core.optics`), with a box around every
visible upper corner index. For the detector's fine-tuning and for its read-rate figures."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.core.poses import pose_to_matrix
from services.core.cards import DETECTOR_CLASSES, full_deck
from services.core.cell import CARD_H, CARD_T, CARD_W, Geometry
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


@dataclass
class RackPhoto:
    photo: np.ndarray
    cards: list  # by slot
    boxes: list[tuple[int, list[float]]]  # (class, x1 y1 x2 y2 pixels) of each card's upper-left index
    deck: Deck
    camera: np.ndarray  # the camera frame the photo was taken from


def rack_photo(twin: Twin, rng: np.random.Generator, decks: tuple[Deck, ...], light: bool = True) -> RackPhoto:
    """Deal from one of ``decks``, fill the rack, take a nudged photo (under random light and
    optics with ``light``)."""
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
    return RackPhoto(photo, cards, index_boxes(twin, cards, camera, deck, 1.0), deck, camera)


PHONE_SPOT = (650.0, 250.0)  # where on the table the card lies for its portrait, clear of the box and rack
# Where the TinyRenderer draws a point, in pixel indices, against its projection in continuous pixel
# coordinates: measured on a flat mark's rendered extent (x matches, rows come out one higher).
RENDER_OFFSET_PX = np.array([0.0, -1.0])


def look_at(eye: np.ndarray, target: np.ndarray, roll_deg: float) -> np.ndarray:
    """A camera frame (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    a = np.radians(roll_deg)
    x, y = x * np.cos(a) + y * np.sin(a), -x * np.sin(a) + y * np.cos(a)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def table_photo(twin: Twin, rng: np.random.Generator, deck: Deck, cards: list, columns: int = 4,
                light: bool = True):
    """A photo of ``cards`` lying face up on the table in rows of ``columns`` (each turned a little;
    one card turned any way) as a phone would take it: from above, tilted up to 25 degrees, under
    random light without glare, held still. Returns (photo, each card's four corners in the photo's
    pixel indices: top-left, top-right, bottom-right, bottom-left of its face)."""
    rest = [c for c in full_deck() if c not in cards]
    twin.deal([rest[int(i)] for i in rng.permutation(len(rest))[:13 - len(cards)]] + list(cards), deck=deck)
    pitch = np.array([CARD_W + 25.0, CARD_H + 25.0])
    grid = np.array([((k % columns) - (min(columns, len(cards)) - 1) / 2, (len(cards) - 1) // columns / 2 - k // columns)
                     for k in range(len(cards))]) * pitch
    centre = np.array([*(np.array(PHONE_SPOT) + rng.uniform(-20, 20, 2)), twin.config.cell.table_z + CARD_T / 2])
    spread = 180 if len(cards) == 1 else 8
    corners_mm = np.array([[-CARD_W / 2, CARD_H / 2, 0], [CARD_W / 2, CARD_H / 2, 0],
                           [CARD_W / 2, -CARD_H / 2, 0], [-CARD_W / 2, -CARD_H / 2, 0]]) + [0, 0, CARD_T / 2]
    poses = []
    for card, (dx, dy) in zip(cards, grid):
        yaw = np.radians(rng.uniform(-spread, spread))
        pose = np.eye(4)
        pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        pose[:3, 3] = centre + [dx, dy, 0]
        twin.lay(card, pose)
        poses.append(pose)
    tilt, azimuth = np.radians(rng.uniform(0, 25)), rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(250, 400) * max(1.0, 0.8 * np.ptp(grid[:, 0]) / 100 + 0.6 * np.ptp(grid[:, 1]) / 100)
    eye = centre + distance * np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    camera = look_at(eye, centre + [*rng.uniform(-15, 15, 2), 0], rng.uniform(-180, 180) if len(cards) == 1 else
                     rng.uniform(-5, 5))
    photo = twin.render(camera)
    pixels = [twin.geometry.project(corners_mm @ pose[:3, :3].T + pose[:3, 3], twin.intrinsics, camera) + RENDER_OFFSET_PX
              for pose in poses]
    return (optics.realistic(rng, photo, 0.6, skip=("motion", "defocus", "glare")) if light else photo), pixels


def write_card_photos(out: Path, deck: Deck, seed: int, config: CellConfig | None = None,
                      progress: bool = True) -> dict[str, np.ndarray]:
    """One phone-like photo per card of ``deck`` (``AS.jpg`` ...) in ``out``; returns each card's
    true corners in its photo."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    twin = Twin(config or CellConfig())
    rng = np.random.default_rng(seed)
    truth = {}
    try:
        for k, card in enumerate(full_deck()):
            photo, corners = table_photo(twin, rng, deck, [card])
            cv2.imwrite(str(out / f"{card}.jpg"), photo, [cv2.IMWRITE_JPEG_QUALITY, 92])
            truth[str(card)] = corners[0]
            if progress:
                print(f"\rcard photos {k + 1}/52", end="", file=sys.stderr, flush=True)
    finally:
        twin.close()
    if progress:
        print(file=sys.stderr)
    return truth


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
            shot = rack_photo(twin, rng, decks)
            photo, boxes, deck = shot.photo, shot.boxes, shot.deck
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
