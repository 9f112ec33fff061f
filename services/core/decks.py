"""Card decks: the faces the twin shows, the synthetic scenes are made of, and the detector learns.

A deck is a folder in the layout of the project's deck collection: 52 face images named by the
card (``AS.png``, ``10H.png``, ... ``KC.png``), an optional ``back.png``, and ``index.json`` with
the licence and each card's top-left corner-index box as fractions of the card. Where
``index.json`` gives no box for a card, the box is found from the face image
(:func:`find_index_box`). The drawn styles of :mod:`services.core.cardface` are decks too
(:func:`drawn_deck`), so everything that takes a deck takes either.

``resolve_deck(spec)`` turns what a user writes (``sim.deck``, ``--decks``) into a deck: the name
of a deck shipped in the package (``knoll``, ``sylly``), a drawn style (``classic``, ...), or a
folder path.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path

import cv2
import numpy as np

from .cardface import STYLES, card_mask, render_back, render_face
from .datasets import contact_sheet
from .cards import Card, full_deck, parse_card
from .errors import ConfigError

SHIPPED_DECKS = Path(__file__).with_name("shipped_decks")
ASPECT_RANGE = (0.58, 0.80)  # width / height: bridge cards are 0.64, poker cards 0.72
CORNERS = ("top-left", "top-right", "bottom-right", "bottom-left")
Box = tuple[float, float, float, float]
PX_PER_MM = 4.0  # of the faces an enrolment writes
FACE_PX = (int(63 * PX_PER_MM), int(88 * PX_PER_MM))  # (w, h)


class DeckError(ConfigError):
    """A deck folder that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class Face:
    image: np.ndarray  # BGR uint8, h x w
    alpha: np.ndarray  # uint8 h x w, 255 on the card
    boxes: tuple[Box, ...]  # every printed corner index (x1, y1, x2, y2) in face pixels; the first is top-left

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]


@dataclass(frozen=True)
class Deck:
    name: str
    faces: dict  # Card -> Face
    back: Face
    licence: str
    source: str  # the folder, or "drawn style NAME"

    def face(self, card: Card) -> Face:
        return self.faces[card]

    def index_box_fraction(self, card: Card) -> Box:
        """The top-left index box as fractions of the card's width and height."""
        face = self.faces[card]
        w, h = face.size
        x1, y1, x2, y2 = face.boxes[0]
        return x1 / w, y1 / h, x2 / w, y2 / h


def corner_boxes(box: Box, w: int, h: int, corners) -> tuple[Box, ...]:
    """The top-left index box and where the same index sits in the other printed corners."""
    x1, y1, x2, y2 = box
    at = {"top-left": (x1, y1, x2, y2), "top-right": (w - x2, y1, w - x1, y2),
          "bottom-right": (w - x2, h - y2, w - x1, h - y1), "bottom-left": (x1, h - y2, x2, h - y1)}
    return tuple(at[c] for c in CORNERS if c in corners)


# --- finding the index on a face -----------------------------------------------------------
def _paper_colour(image: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """The colour of the paper around the corner index: the corner's pixels split in two by
    brightness (Otsu), the larger part's median. (A histogram mode picked a bold black index
    over a paper shaded unevenly by the light.)"""
    h, w = alpha.shape
    band = (slice(int(0.02 * h), int(0.45 * h)), slice(int(0.02 * w), int(0.35 * w)))
    pixels = image[band][alpha[band] > 127].reshape(-1, 3)
    if not len(pixels):
        return np.array([255, 255, 255])
    gray = cv2.cvtColor(pixels.reshape(-1, 1, 3), cv2.COLOR_BGR2GRAY).ravel()
    threshold, _ = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    light = gray > threshold
    paper = pixels[light] if light.sum() >= len(light) / 2 else pixels[~light]
    return np.median(paper, 0)


ROUNDED_CORNER = 0.12  # of the card's width: the largest corner radius printed decks have
INK_LEVEL = 70  # how far (the largest channel's difference) a pixel of ink is from the paper colour


def _ink(image: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Pixels of the top-left zone far from the paper colour, without the card's outline and
    frame lines (blobs lying mostly along the card's edge or spanning the zone)."""
    h, w = alpha.shape
    zh, zw = int(0.45 * h), int(0.34 * w)
    paper = _paper_colour(image, alpha)
    diff = np.abs(image[:zh, :zw].astype(np.int32) - paper).max(2)
    ink = ((diff > INK_LEVEL) & (alpha[:zh, :zw] > 127)).astype(np.uint8)
    ink &= ~_frame_lines(ink)  # a suit sign touching a printed frame would go with the frame
    inside = cv2.copyMakeBorder((alpha > 127).astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    band = max(2.5, 0.03 * w)
    edge = cv2.distanceTransform(inside, cv2.DIST_L2, 3)[1:zh + 1, 1:zw + 1] < band
    # beyond the rounded corner: the table, where a face cut from a photo has it (no glyph is printed there)
    r = ROUNDED_CORNER * w
    y, x = np.mgrid[:zh, :zw]
    edge |= (x < r) & (y < r) & ((x - r) ** 2 + (y - r) ** 2 > (r - band) ** 2)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(ink, connectivity=8)
    on_edge = np.bincount(labels[edge], minlength=n) / np.maximum(stats[:, 4], 1)
    spans = (stats[:, 2] > 0.8 * zw) | (stats[:, 3] > 0.8 * zh)
    drop = (on_edge > 0.4) | spans
    drop[0] = True
    return ~drop[labels] & (ink > 0)


def _frame_lines(ink: np.ndarray) -> np.ndarray:
    """The straight runs of ``ink`` (0/1) longer than any glyph's stroke: frame lines and the
    card's outline, widened by a pixel (their antialiased sides), as 0/1."""
    zh, zw = ink.shape
    runs = [cv2.morphologyEx(ink, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, size))
            for size in ((1, max(3, zh // 2)), (max(3, int(0.8 * zw)), 1))]
    return cv2.dilate(runs[0] | runs[1], np.ones((3, 3), np.uint8))


def find_index_glyphs(image: np.ndarray, alpha: np.ndarray) -> tuple[tuple, tuple | None] | None:
    """The top-left corner index's rank glyph (a 10's two digits) and the small suit sign under it
    (None where none is found), each (x1, y1, x2, y2) in face pixels; None when no glyph is found."""
    h, w = alpha.shape
    ink = _ink(image, alpha).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(ink, connectivity=8)
    min_area = max(3, int(2e-4 * w * h))
    blobs = [tuple(int(v) for v in stats[i, :4]) for i in range(1, n) if stats[i, 4] >= min_area]
    blobs = [(x, y, x + bw, y + bh) for x, y, bw, bh in blobs if bw < 0.3 * w and bh < 0.3 * h]
    if not blobs:
        return None
    rank = min(blobs, key=lambda b: b[0] + b[1])
    rest = [b for b in blobs if b != rank]
    rank = _merge_row(rank, rest)
    return rank, _below(rank, rest)


def find_index_box(image: np.ndarray, alpha: np.ndarray) -> Box | None:
    """The top-left corner index (rank glyph, a 10's two digits, the small suit sign under it) of
    a face, in face pixels with a margin of 1 px (2 px for faces 150 px wide or more); None when no
    glyph is found."""
    glyphs = find_index_glyphs(image, alpha)
    if glyphs is None:
        return None
    (rank, suit), (h, w) = glyphs, alpha.shape
    x1, y1, x2, y2 = rank if suit is None else (min(rank[0], suit[0]), rank[1], max(rank[2], suit[2]), suit[3])
    m = _margin(w)
    return float(max(0, x1 - m)), float(max(0, y1 - m)), float(min(w, x2 + m)), float(min(h, y2 + m))


def _margin(width: int) -> int:
    """The pixels a found index box leaves about its glyphs on a face ``width`` pixels wide."""
    return 2 if width >= 150 else 1


def _lost_top(image: np.ndarray, alpha: np.ndarray, box, peers_top: float) -> float:
    """``box``'s top raised over the rows of ink that run on from its glyph's top up towards
    ``peers_top`` (a box top), within its columns: a stroke the photo broke off the glyph (the
    thin apex of a red 4) is a blob of its own, too small to count; a deck that prints a rank
    lower than its peers has paper there, and its top stays."""
    m = _margin(alpha.shape[1])
    x1, y1, x2 = int(box[0]) + m, int(box[1]) + m, int(box[2]) - m
    paper = _paper_colour(image, alpha)
    top = y1
    while top - 1 >= peers_top + m and (np.abs(image[top - 1, x1:x2].astype(np.int32) - paper).max(1) > INK_LEVEL).sum() >= 2:
        top -= 1
    return float(top - m) if top < y1 else float(box[1])


# An edge of a found box that fewer than two of its peers share within this share of the deck's
# median index height is the finder's mistake. On 52 twin photos of bellot, three courts' suit signs
# went with the picture under them (50-73 px too low) and a K with the big diamond beside it: cards
# more than 5 px off 7 -> 4. On the faces of the 20 decks at 4 px/mm, 73 -> 57 and no deck with more;
# at their own size, boxes agreeing with index.json (IoU 0.7) 95.3 -> 96.6 %. At 0.05 and 0.04 some
# decks' right boxes moved off.
PEER_TOLERANCE = 0.08
# ... and a top edge more than this share of it (at least a pixel) below both the median top of its
# rank's other suits and that of its suit's other cards of its kind is raised over the ink above it
# (:func:`_lost_top`): the thin apex of a red 4, photographed and rectified, broke off its glyph, and
# bellot's enrolled 4D and 4H lost 5 and 2 px of their boxes' tops. knoll prints its 10H 4 px below its
# other 10s and 2 px below its other hearts, with paper above it
LOST_TOP = 0.02
# ... and a left edge more than this share of it (at least 2 px) left of both those medians goes to the
# nearer: a shade along the card's edge joined the glyph (bellot's enrolled KD 4 px too far left, spider's
# 2D, 6D and AD 2-3 px), too near its peers for the check above. No box of the 22 deck folders moves.
SNUG_LEFT = 0.03
COURTS = ("J", "Q", "K")


def find_index_boxes(faces: dict[Card, tuple[np.ndarray, np.ndarray]]) -> dict[Card, Box | None]:
    """:func:`find_index_box` on each of a deck's faces (card -> (image, alpha), all one size), then
    each edge checked against the card's peers: the other cards of its rank, of its suit and kind
    (courts, or the others), and of its kind. An edge that no two cards of any one of those share
    (within PEER_TOLERANCE of the median index height) is the finder's mistake, a glyph merged with
    the art beside it or lost to glare, and is taken from them: the right edge from its rank's median
    (a rank is as wide on every suit), the others from its kind's (the index sits at one place, each
    suit sign as tall within a kind). Then, against the medians of both its rank and its suit, a left
    edge too far left goes to the nearer (SNUG_LEFT) and a top too low climbs the ink above it (LOST_TOP)."""
    first = {card: find_index_box(image, alpha) for card, (image, alpha) in faces.items()}
    cards = [card for card, box in first.items() if box is not None]
    if len(cards) < 3:
        return first
    boxes = np.array([first[card] for card in cards], np.float64)
    index_height = float(np.median(boxes[:, 3] - boxes[:, 1]))
    tolerance = max(2.0, PEER_TOLERANCE * index_height)
    ranks = np.array([card.rank for card in cards])
    suits = np.array([card.suit for card in cards])
    court = np.array([card.rank_text in COURTS for card in cards])
    out = dict(first)
    for i, card in enumerate(cards):
        others = np.arange(len(cards)) != i
        kind = (court == court[i]) & others
        rank = (ranks == ranks[i]) & others
        suit = (suits == suits[i]) & kind
        peers = (rank, suit, kind)
        box = boxes[i].copy()
        for edge in range(4):
            near = np.abs(boxes[:, edge] - box[edge]) <= tolerance
            if max(int(np.sum(near & group)) for group in peers) < 2 and kind.sum() >= 2:
                source = rank if edge == 2 and rank.sum() >= 2 else kind
                box[edge] = float(np.median(boxes[source, edge]))
        if rank.sum() >= 2 and suit.sum() >= 2:
            lefts = (float(np.median(boxes[rank, 0])), float(np.median(boxes[suit, 0])))
            if min(lefts) - box[0] > max(2.0, SNUG_LEFT * index_height):
                box[0] = min(lefts)
            # a top below both its rank's and its suit's may have lost a stroke
            top = max(float(np.median(boxes[rank, 1])), float(np.median(boxes[suit, 1])))
            if box[1] - top > max(1.0, LOST_TOP * index_height):
                box[1] = _lost_top(*faces[card], box, top)
        out[card] = tuple(float(v) for v in box)
    return out


def _merge_row(rank: tuple, blobs: list) -> tuple:
    """The rank glyph with the pieces beside it on its line (the 0 of a 10, a broken glyph):
    top-aligned with it, about as tall, close by."""
    merged = True
    while merged:
        merged = False
        rh = rank[3] - rank[1]
        for b in list(blobs):
            bh = b[3] - b[1]
            if abs(b[1] - rank[1]) <= 0.2 * rh and 0.7 * rh <= bh <= 1.3 * rh and -2 <= b[0] - rank[2] < 0.4 * rh:
                rank = (min(rank[0], b[0]), min(rank[1], b[1]), max(rank[2], b[2]), max(rank[3], b[3]))
                blobs.remove(b)
                merged = True
    return rank


def _below(rank: tuple, blobs: list) -> tuple | None:
    """The suit sign under the rank: the nearest blob below it, centred under the rank."""
    rh, rw = rank[3] - rank[1], rank[2] - rank[0]
    centre = (rank[0] + rank[2]) / 2

    def centred(b):
        return abs((b[0] + b[2]) / 2 - centre) <= 0.5 * max(rw, b[2] - b[0]) + 1

    under = [b for b in blobs if b[1] >= rank[3] - 2 and b[1] - rank[3] < 1.2 * rh and centred(b)]
    if not under:
        return None
    sign = min(under, key=lambda b: b[1])
    # a suit sign drawn in pieces: the pieces on its line join it (on the sign's own rows: a piece
    # of the picture that touched bellot's KC's club took more of the picture with it)
    suit = sign
    for b in under:
        if b is not sign and b[1] < sign[3] and b[3] > sign[1]:
            suit = (min(suit[0], b[0]), min(suit[1], b[1]), max(suit[2], b[2]), max(suit[3], b[3]))
    return suit


# --- loading --------------------------------------------------------------------------------
def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DeckError(f"{path}: not a readable image")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.dtype != np.uint8:
        image = (image / 257).astype(np.uint8)
    if image.shape[2] == 4:
        return np.ascontiguousarray(image[..., :3]), np.ascontiguousarray(image[..., 3])
    return image, np.full(image.shape[:2], 255, np.uint8)


def _index_json(folder: Path) -> dict:
    path = folder / "index.json"
    if not path.exists():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DeckError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise DeckError(f"{path}: expected a JSON object")
    boxes = meta.get("index_boxes", {})
    if not isinstance(boxes, dict):
        raise DeckError(f"{path}: index_boxes must be an object of card: [x0, y0, x1, y1]")
    for name, box in boxes.items():
        ok = isinstance(box, list) and len(box) == 4 and all(isinstance(v, (int, float)) for v in box)
        if not ok or not (0 <= box[0] < box[2] <= 1 and 0 <= box[1] < box[3] <= 1):
            raise DeckError(f"{path}: index_boxes[{name!r}] must be [x0, y0, x1, y1], fractions with x0 < x1, y0 < y1")
    corners = meta.get("index_corners", ["top-left", "bottom-right"])
    if not isinstance(corners, list) or not set(corners) <= set(CORNERS) or "top-left" not in corners:
        raise DeckError(f"{path}: index_corners must list corners among {', '.join(CORNERS)}, top-left included")
    return meta


def _face_file(folder: Path, card: Card) -> Path:
    for ext in (".png", ".jpg", ".jpeg"):
        path = folder / f"{card}{ext}"
        if path.exists():
            return path
    raise DeckError(f"{folder}: card {card} is missing (expected {card}.png)")


def load_deck_folder(folder: Path | str) -> Deck:
    """Load and check a deck folder; a missing card, an unreadable image, a face of another size or
    a wrong aspect, or a bad ``index.json`` raises :class:`DeckError` naming the file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DeckError(f"{folder}: no such deck folder")
    meta = _index_json(folder)
    boxes = {k.upper(): v for k, v in meta.get("index_boxes", {}).items()}
    corners = meta.get("index_corners", ["top-left", "bottom-right"])
    images, size = {}, None
    for card in full_deck():
        path = _face_file(folder, card)
        image, alpha = _read_image(path)
        h, w = alpha.shape
        if not ASPECT_RANGE[0] <= w / h <= ASPECT_RANGE[1]:
            raise DeckError(f"{path}: a face {w} x {h} px is not card-shaped "
                            f"(width / height {w / h:.2f}, expected {ASPECT_RANGE[0]}-{ASPECT_RANGE[1]})")
        size = size or (w, h)
        if (w, h) != size:
            raise DeckError(f"{path}: {w} x {h} px, the deck's other faces are {size[0]} x {size[1]}")
        images[card] = (image, alpha)
    w, h = size
    found = find_index_boxes({card: face for card, face in images.items() if str(card) not in boxes})
    faces = {}
    for card, (image, alpha) in images.items():
        if str(card) in boxes:
            x0, y0, x1, y1 = boxes[str(card)]
            box = (x0 * w, y0 * h, x1 * w, y1 * h)
        elif found[card] is None:
            raise DeckError(f"{_face_file(folder, card)}: no corner index found, and index.json gives no box for {card}")
        else:
            box = found[card]
        faces[card] = Face(image, alpha, corner_boxes(box, w, h, corners))
    back_path = folder / "back.png"
    back = _read_image(back_path) if back_path.exists() else None
    if back is not None and back[0].shape[:2] != (size[1], size[0]):
        back = tuple(cv2.resize(a, size, interpolation=cv2.INTER_AREA) for a in back)
    if back is None:  # a plain back of the face's size
        image = cv2.resize(render_back("classic"), size, interpolation=cv2.INTER_AREA)
        back = (image, cv2.resize(card_mask(), size, interpolation=cv2.INTER_AREA))
    return Deck(folder.name, faces, Face(back[0], back[1], ()), str(meta.get("license", "unknown")), str(folder))


def drawn_deck(style: str) -> Deck:
    """A drawn style as a deck."""
    mask = card_mask()
    faces = {}
    for card in full_deck():
        image, boxes = render_face(card, style)
        faces[card] = Face(image, mask, tuple(boxes))
    return Deck(style, faces, Face(render_back(style), mask, ()), "the project's own drawing (MIT)",
                f"drawn style {style}")


def shipped_deck_names() -> tuple[str, ...]:
    return tuple(sorted(p.name for p in SHIPPED_DECKS.iterdir() if (p / "index.json").exists()))


def deck_spec_error(spec: str) -> str | None:
    """Why ``spec`` names no deck (None when it names one), without loading it."""
    if spec in STYLES or spec in shipped_deck_names() or Path(spec).is_dir():
        return None
    return (f"{spec!r} is neither a deck folder, a shipped deck ({', '.join(shipped_deck_names())}) "
            f"nor a drawn style ({', '.join(STYLES)})")


@lru_cache(maxsize=32)
def resolve_deck(spec: str) -> Deck:
    """A deck from a drawn style name, a shipped deck name, or a folder path."""
    if spec in STYLES:
        return drawn_deck(spec)
    if spec in shipped_deck_names():
        return load_deck_folder(SHIPPED_DECKS / spec)
    error = deck_spec_error(spec)
    if error:
        raise DeckError(error)
    return load_deck_folder(Path(spec))


# --- faces cut from photos ------------------------------------------------------------------
def rectify(image: np.ndarray, quad: np.ndarray, size: tuple[int, int] = FACE_PX) -> np.ndarray:
    """The part of ``image`` under ``quad`` (4 x 2 in the image's pixel indices: top-left, top-right,
    bottom-right, bottom-left) as a picture of ``size`` (w, h)."""
    w, h = size
    # the quad's corners are the outer corners of the picture's corner pixels (a pixel's centre is its index)
    target = np.float32([[0, 0], [w, 0], [w, h], [0, h]]) - 0.5
    return cv2.warpPerspective(image, cv2.getPerspectiveTransform(quad.astype(np.float32), target), (w, h),
                               flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


# the photo's light taken off
PAPER_BAND_MM = (1.5, 4.0)  # inside a face's edge, where its paper shows on nearly every card
ART_HUE = 0.08  # a band further from the deck's paper hue than a light's tint takes it is the face's art


def _inside(h: int, w: int, inset_mm: float) -> np.ndarray:
    """A face's pixels at least ``inset_mm`` inside its rounded outline."""
    y, x = np.mgrid[:h, :w].astype(np.float32)
    dx, dy = np.minimum(x, w - 1 - x), np.minimum(y, h - 1 - y)
    r, inset = ROUNDED_CORNER * w, inset_mm * PX_PER_MM
    beyond_corner = (dx < r) & (dy < r) & ((r - dx) ** 2 + (r - dy) ** 2 > (r - inset) ** 2)
    return (np.minimum(dx, dy) >= inset) & ~beyond_corner


def _paper_plane(face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(plane, hue): the paper's colour over a face (h x w x 3) as one plane per channel fitted to
    the bright pixels of the band inside its edge (past the outline, clear of the rounded corners),
    and the paper's hue there (each channel's share of the pixel's sum)."""
    h, w = face.shape[:2]
    y, x = np.mgrid[:h, :w].astype(np.float32)
    inset = np.minimum(np.minimum(x, w - 1 - x), np.minimum(y, h - 1 - y)) / PX_PER_MM
    r = ROUNDED_CORNER * w
    corner = (np.minimum(x, w - 1 - x) < r) & (np.minimum(y, h - 1 - y) < r)
    band = (inset >= PAPER_BAND_MM[0]) & (inset <= PAPER_BAND_MM[1]) & ~corner
    grey = face.min(2).astype(np.float32)
    chroma = face / np.maximum(face.sum(2, keepdims=True), 1.0)  # the paper's hue, whatever the light's level
    paper = np.median(chroma[band], 0)
    bright = band & (grey >= 0.8 * np.percentile(grey[band], 90))
    paper_hued = bright & (np.abs(chroma - paper).max(2) <= 0.02)
    if paper_hued.sum() >= 100:  # else no paper: the band's brightest
        bright = paper_hued
    design = np.stack([x[bright], y[bright], np.ones(bright.sum(), np.float32)], 1)
    planes = np.linalg.lstsq(design, face[bright].astype(np.float32), rcond=None)[0]  # 3 x 3 channels
    return np.stack([x, y, np.ones_like(x)], -1) @ planes, paper


# A shadow across the card (a hand, the phone) is soft and only darkens: the paper under it keeps its
# hue and at least SHADOW_FLOOR of the plane's light. Ink is darker than the paper around it by more
# than INK_SHARE. The field is the paper pixels' average about each pixel, from the finest of
# FIELD_SIGMAS_MM that has PAPER_SUPPORT of paper near it (a big pip or a court's picture take wider).
SHADOW_FLOOR = 0.35
INK_SHARE = 0.15
PAPER_HUE = 0.03
FIELD_SIGMAS_MM = (2.0, 6.0, 16.0)
PAPER_SUPPORT = 0.25


def _paper_field(face: np.ndarray, plane: np.ndarray, hue: np.ndarray) -> np.ndarray:
    """The paper's colour over a face (h x w x 3) as the light left it, a shadow across it included:
    its :func:`_paper_plane` as a first guess, then the local average of the pixels that look like
    paper under it (its hue, not much darker than the field around them), twice."""
    h, w = face.shape[:2]
    pixels = face.astype(np.float32)
    inside = _inside(h, w, PAPER_BAND_MM[0])
    chroma = pixels / np.maximum(pixels.sum(2, keepdims=True), 1.0)
    hued = inside & (np.abs(chroma - hue).max(2) <= PAPER_HUE)
    grey = pixels.min(2)
    paper = hued & (grey >= SHADOW_FLOOR * np.maximum(plane.min(2), 1.0))
    field = plane
    for _ in range(2):
        field = _local_average(pixels, paper, plane)
        paper = hued & (grey >= (1 - INK_SHARE) * np.maximum(field.min(2), 1.0))
    return field


def _local_average(pixels: np.ndarray, weight: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Each pixel's average of ``pixels`` where ``weight`` (a normalised Gaussian average) at the
    finest of FIELD_SIGMAS_MM with PAPER_SUPPORT; ``fallback`` where none has. Averaged at a pixel a
    millimetre: the field is smooth, and full-size blurs this wide took half a second a face."""
    h, w = weight.shape
    small = (max(1, round(w / PX_PER_MM)), max(1, round(h / PX_PER_MM)))
    shrink = partial(cv2.resize, dsize=small, interpolation=cv2.INTER_AREA)
    grow = partial(cv2.resize, dsize=(w, h), interpolation=cv2.INTER_LINEAR)
    weights = weight.astype(np.float32)
    mass, amount = shrink(weights), shrink(pixels * weights[..., None])
    out, open_ = fallback.copy(), np.ones(weight.shape, bool)
    for sigma in FIELD_SIGMAS_MM:
        blur = partial(cv2.GaussianBlur, ksize=(0, 0), sigmaX=sigma, borderType=cv2.BORDER_REPLICATE)
        support = blur(mass)
        take = open_ & (grow(support) >= PAPER_SUPPORT)
        out[take] = grow(blur(amount) / np.maximum(support, 1e-6)[..., None])[take]
        open_ &= ~take
    return out


def even_light(faces: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Faces cut from photos (each under its own light: brightness, its fall-off across the card,
    colour, black level) as one deck under one white light: each face's paper the deck's own paper
    colour at full brightness, its darkest ink black (a face printed to its edge, where no paper
    shows, as photographed). The faces are the cards' print, not the photos' light, which the twin
    and training add again."""
    planes = {name: _paper_plane(face) for name, face in faces.items()}
    fields = {name: np.maximum(_paper_field(face, *planes[name]), 1.0) for name, face in faces.items()}
    centres = {name: plane[plane.shape[0] // 2, plane.shape[1] // 2] for name, (plane, _) in planes.items()}
    paper = np.median(list(centres.values()), 0)
    hue = paper / paper.sum()
    paper = 255 * paper / paper.max()  # a cream paper stays cream

    def evened(face: np.ndarray, field: np.ndarray) -> np.ndarray:
        black = min(float(np.percentile(face.min(2), 0.5)), 0.5 * float(field.min()))
        return np.clip((face - black) / (field - black) * paper, 0, 255).astype(np.uint8)

    def art_to_the_edge(name: str) -> bool:
        return np.abs(centres[name] / centres[name].sum() - hue).max() > ART_HUE

    return {name: face if art_to_the_edge(name) else evened(face, fields[name]) for name, face in faces.items()}


def face_mask() -> np.ndarray:
    """The rounded-corner outline of a face an enrolment writes (FACE_PX), 255 inside."""
    return cv2.resize(card_mask(), FACE_PX, interpolation=cv2.INTER_AREA)


def write_deck(faces: dict[str, tuple[np.ndarray, dict]], out: Path, source: str) -> Path:
    """A deck folder in the collection's layout from rectified faces (card -> (BGR face of FACE_PX,
    where it came from)), index boxes found on each and checked against the others
    (:func:`find_index_boxes`), with a contact sheet; written whole or not at all."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DeckError(f"{out}: the folder exists and is not empty; choose a new deck folder")
    w, h = FACE_PX
    mask = face_mask()
    boxes, origin = {}, {}
    evened = even_light({name: face for name, (face, _) in faces.items()})
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        staging = Path(tmp) / "deck"
        staging.mkdir()
        card_of = {name: parse_card(name) for name in faces}
        found = find_index_boxes({card: (evened[name], mask) for name, card in card_of.items()})
        for name, (_, where) in faces.items():
            face, box = evened[name], found[card_of[name]]
            if box is None:
                raise DeckError(f"{where}: no corner index found on {name}")
            boxes[name] = [round(box[0] / w, 4), round(box[1] / h, 4), round(box[2] / w, 4), round(box[3] / h, 4)]
            origin[name] = where
            cv2.imwrite(str(staging / f"{name}.png"), np.dstack([face, mask]))
        meta = {"source": source, "license": "the user's own photos", "size": [w, h],
                "px_per_mm": PX_PER_MM, "index_boxes": boxes, "index_corners": ["top-left", "bottom-right"],
                "back": None, "alpha": True, "enrolled_from": origin}
        (staging / "index.json").write_text(json.dumps(meta, indent=1))
        deck = load_deck_folder(staging)  # the same checks as any deck folder
        cards = full_deck()
        sheet = contact_sheet([deck.face(c).image for c in cards], [np.array(deck.face(c).boxes[:1]) for c in cards],
                              [str(c) for c in cards], columns=13, width=w // 2)
        cv2.imwrite(str(staging / "contact-sheet.png"), sheet)
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.exists():
            out.rmdir()
        shutil.move(str(staging), str(out))
    return out
