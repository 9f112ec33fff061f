"""Seeded synthetic scenes for the detector: the faces of decks (deck folders or the project's
drawn styles, :mod:`services.core.decks`) laid out like the rack (rows, lower index hidden behind
a board) or scattered, on generated backgrounds, with perspective, rotation, scale and occlusion,
then the light and optics of a real camera (:mod:`services.core.optics`). Boxes surround every
printed corner index, as in the Roboflow playing-cards dataset; a box is kept only where at least
90 % of it is visible. An index hidden in part (a quarter of it seen at least, under a neighbour or
past the frame) is not labelled but kept apart, as partly hidden: a detector finding it is neither
right nor wrong (PASCAL VOC's "difficult" objects), so the figures do not count a found index the
scene left unlabelled as a false one.

``write_yolo_dataset`` writes such scenes as a YOLO-format folder (``data.yaml``, ``images/``,
``labels/``) that this project and Ultralytics both train on, the partly hidden indices in
``partly-hidden/`` (the same format, read by :func:`dataset.load_dataset`), with ``decks.txt`` (the deck of each
scene, for per-deck figures) and ``samples.jpg`` (a contact sheet of the first scenes with their
boxes, for a person to check).
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.core import optics
from services.core.cards import Card, class_index
from services.core.cardface import STYLE_NAMES
from services.core.datasets import HIDDEN_FOLDER, contact_sheet, write_data_yaml, write_labels
from services.core.decks import Deck, Face, drawn_deck

VISIBLE_FRACTION = 0.9
# an unlabelled index seen at least this much is partly hidden (found or not, it counts neither
# way): 301 of them beside 2,574 labelled on 400 scenes of bellot, where most of the false boxes a
# fine-tuned detector scored 0.7 or more were such indices in plain sight; so counted, the same models
# read knoll's and bellot's scenes 0.9797 -> 0.9852 and 0.9228 -> 0.9303 (MODEL_CARD.md, session 30)
HIDDEN_FLOOR = 0.25


@dataclass
class Scene:
    image: np.ndarray  # BGR uint8
    boxes: np.ndarray  # [N, 4] x1 y1 x2 y2 pixels
    classes: np.ndarray  # [N] detector class index
    hidden_boxes: np.ndarray  # [M, 4] the partly hidden indices, clipped to the image
    hidden_classes: np.ndarray  # [M]


def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    kind = rng.integers(5)
    if kind == 0:  # smooth noise
        small = rng.integers(0, 256, (rng.integers(2, 12), rng.integers(2, 12), 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    elif kind == 1:  # gradient
        c0, c1 = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
        t = np.linspace(0, 1, w if rng.random() < 0.5 else h)
        line = (c0[None] * (1 - t[:, None]) + c1[None] * t[:, None]).astype(np.uint8)
        img = np.broadcast_to(line[None] if len(t) == w else line[:, None], (h, w, 3)).copy()
    elif kind == 2:  # wood / fabric stripes
        base = rng.integers(40, 220, 3)
        yy, xx = np.mgrid[0:h, 0:w]
        angle = rng.uniform(0, math.pi)
        freq = rng.uniform(0.02, 0.3)
        wave = np.sin((xx * math.cos(angle) + yy * math.sin(angle)) * freq + rng.uniform(0, 6))
        img = np.clip(base[None, None] * (0.8 + 0.2 * wave[..., None]), 0, 255).astype(np.uint8)
    elif kind == 3:  # clutter of shapes
        img = np.full((h, w, 3), rng.integers(0, 256, 3), np.uint8)
        for _ in range(rng.integers(5, 30)):
            colour = tuple(int(c) for c in rng.integers(0, 256, 3))
            p = tuple(int(v) for v in (rng.integers(0, w), rng.integers(0, h)))
            if rng.random() < 0.5:
                cv2.circle(img, p, int(rng.integers(5, 80)), colour, -1 if rng.random() < 0.6 else 3)
            else:
                q = tuple(int(v) for v in (rng.integers(0, w), rng.integers(0, h)))
                cv2.rectangle(img, p, q, colour, -1 if rng.random() < 0.5 else 4)
    else:  # felt: a plain colour
        img = np.full((h, w, 3), rng.integers(0, 256, 3), np.uint8)
    return _add_noise(rng, img, rng.uniform(2, 18), channels=1 if rng.random() < 0.5 else 3)


def _add_noise(rng, img: np.ndarray, sigma: float, channels: int = 3) -> np.ndarray:
    noise = rng.standard_normal((*img.shape[:2], channels), dtype=np.float32) * np.float32(sigma)
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def _card_homography(rng, face: Face, cx, cy, width_px, angle_deg, jitter) -> np.ndarray:
    """Homography from face pixels to scene pixels: centre, card width, rotation, corner jitter."""
    w, h = face.size
    scale = width_px / w
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    centred = (src - [w / 2, h / 2]) * scale
    dst = centred @ rot.T + [cx, cy]
    dst += rng.normal(0, jitter * scale * w, dst.shape)
    return cv2.getPerspectiveTransform(src, dst.astype(np.float32))


class _Canvas:
    """Pastes cards and occluders, tracking which card owns each pixel."""

    def __init__(self, background: np.ndarray):
        self.image = background
        self.owner = np.full(background.shape[:2], -1, np.int32)
        self.labels: list[tuple[int, np.ndarray, int]] = []  # (owner id, quad, class)

    def paste_card(self, face: Face, card: Card | None, H: np.ndarray) -> None:
        h, w = self.image.shape[:2]
        ident = len(self.labels) + 1000 * (card is None)
        fw, fh = face.size
        corners = cv2.perspectiveTransform(np.float32([[[0, 0], [fw, 0], [fw, fh], [0, fh]]]), H)[0]
        x0, y0 = np.maximum(np.floor(corners.min(0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(corners.max(0)).astype(int) + 1, [w, h])
        if x1 > x0 and y1 > y0:  # warp into the card's own region of the scene only
            Hroi = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64) @ H
            size = (int(x1 - x0), int(y1 - y0))
            shrink = abs(np.linalg.det(H[:2, :2])) < 1
            warped = cv2.warpPerspective(face.image, Hroi, size, flags=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(face.alpha, Hroi, size)
            alpha = mask.astype(np.float32)[..., None] / 255
            roi = self.image[y0:y1, x0:x1]
            self.image[y0:y1, x0:x1] = (roi * (1 - alpha) + warped * alpha).astype(np.uint8)
            self.owner[y0:y1, x0:x1][mask > 127] = ident
        if card is None:
            return
        for bx1, by1, bx2, by2 in face.boxes:
            quad = cv2.perspectiveTransform(np.float32([[[bx1, by1], [bx2, by1], [bx2, by2], [bx1, by2]]]), H)[0]
            self.labels.append((ident, quad, class_index(card)))

    def occlude(self, poly: np.ndarray, colour) -> None:
        cv2.fillPoly(self.image, [poly.astype(np.int32)], colour, cv2.LINE_AA)
        cv2.fillPoly(self.owner, [poly.astype(np.int32)], -2)

    def visible_labels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes, classes) of the indices seen whole (VISIBLE_FRACTION of them, inside the
        image), then (boxes, classes) of the partly hidden ones (HIDDEN_FLOOR), clipped to it."""
        h, w = self.owner.shape
        labelled, hidden = ([], []), ([], [])
        for ident, quad, cls in self.labels:
            x1, y1 = quad.min(0)
            x2, y2 = quad.max(0)
            ox, oy = int(np.floor(x1)), int(np.floor(y1))
            region = np.zeros((int(y2) - oy + 2, int(x2) - ox + 2), np.uint8)
            cv2.fillPoly(region, [np.round(quad - [ox, oy]).astype(np.int32)], 1)
            area = region.sum()
            if area < 20:
                continue
            top, left = max(oy, 0), max(ox, 0)  # the part of the box inside the image
            owner = self.owner[top:oy + region.shape[0], left:ox + region.shape[1]]
            inside = region[top - oy:top - oy + owner.shape[0], left - ox:left - ox + owner.shape[1]]
            seen = (owner[inside > 0] == ident).sum()
            whole = x1 >= 0 and y1 >= 0 and x2 <= w and y2 <= h and seen >= VISIBLE_FRACTION * area
            target = labelled if whole else hidden if seen >= HIDDEN_FLOOR * area else None
            if target is not None:
                target[0].append(np.clip([x1, y1, x2, y2], 0, [w, h, w, h]))
                target[1].append(cls)
        return (*_arrays(*labelled), *_arrays(*hidden))


def _arrays(boxes: list, classes: list) -> tuple[np.ndarray, np.ndarray]:
    return np.array(boxes, np.float32).reshape(-1, 4), np.array(classes, np.int64)


def _rack_layout(rng, canvas: _Canvas, cards: list[Card], deck: Deck, w: int, h: int) -> None:
    cw = rng.uniform(60, 150)  # card width in scene pixels
    ch = cw / deck.back.size[0] * deck.back.size[1]
    rows = rng.integers(1, 3)
    pitch = cw * rng.uniform(0.95, 1.25)
    row_gap = ch * rng.uniform(0.55, 0.8)
    top = rng.uniform(-0.1 * ch, h - rows * row_gap - 0.3 * ch)
    board = tuple(int(c) for c in rng.integers(0, 256, 3))
    for row in range(rows):
        n = int(rng.integers(4, 9))
        left = rng.uniform(-0.3 * cw, max(0.0, w - n * pitch))
        cy = top + row * row_gap + ch / 2
        for i in range(n):
            if not cards:
                return
            card = cards.pop()
            face = deck.face(card)
            H = _card_homography(rng, face, left + i * pitch + cw / 2, cy + rng.normal(0, 2), cw,
                                 rng.normal(0, 3), 0.015)
            canvas.paste_card(face, card, H)
        board_top = cy + ch * rng.uniform(0.05, 0.3)
        canvas.occlude(np.array([[0, board_top], [w, board_top + rng.normal(0, 5)], [w, cy + ch * 0.55],
                                 [0, cy + ch * 0.55]]), board)


def _scatter_layout(rng, canvas: _Canvas, cards: list[Card], deck: Deck, w: int, h: int) -> None:
    for _ in range(int(rng.integers(2, 8))):
        card = cards.pop()
        face_down = rng.random() < 0.1
        face = deck.back if face_down else deck.face(card)
        H = _card_homography(rng, face, rng.uniform(0, w), rng.uniform(0, h), rng.uniform(60, 165),
                             rng.uniform(-180, 180), 0.03)
        canvas.paste_card(face, None if face_down else card, H)


def make_scene(rng: np.random.Generator, deck: Deck, size: tuple[int, int] = (640, 480)) -> Scene:
    """One synthetic scene of ``size`` (w, h) with the cards of ``deck``."""
    w, h = size
    canvas = _Canvas(_background(rng, w, h))
    cards = [Card.from_index(int(i)) for i in rng.permutation(52)]
    if rng.random() < 0.6:
        _rack_layout(rng, canvas, cards, deck, w, h)
    else:
        _scatter_layout(rng, canvas, cards, deck, w, h)
    return Scene(optics.realistic(rng, canvas.image), *canvas.visible_labels())


SHEET_SCENES = 16


def write_yolo_dataset(out: Path, count: int, seed: int, decks: tuple[Deck, ...] | None = None, size=(640, 480),
                       progress: bool = True) -> Path:
    """Write ``count`` seeded scenes as a YOLO-format dataset folder, the decks (default: the drawn
    training styles) taking turns; returns its data.yaml."""
    decks = decks or tuple(drawn_deck(style) for style in STYLE_NAMES)
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    (out / HIDDEN_FOLDER).mkdir(parents=True, exist_ok=True)
    sheet: list[tuple] = []
    deck_of = []
    for i in range(count):
        deck = decks[i % len(decks)]
        scene = make_scene(np.random.default_rng([seed, i]), deck, size)
        name = f"scene_{i:06d}"
        write_labels(out, name, scene.image, scene.boxes, scene.classes, (scene.hidden_boxes, scene.hidden_classes))
        deck_of.append(f"{name}.jpg {deck.name}")
        if len(sheet) < SHEET_SCENES:
            sheet.append((scene.image, scene.boxes, deck.name))
        if progress and (i + 1) % max(1, count // 50) == 0:
            print(f"\rsynthetic scenes {i + 1}/{count}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    (out / "decks.txt").write_text("\n".join(deck_of) + "\n")
    if sheet:
        cv2.imwrite(str(out / "samples.jpg"), contact_sheet(*map(list, zip(*sheet))), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return write_data_yaml(out)
