"""The project's own card faces, drawn with OpenCV: corner indices (rank over suit) top-left
and bottom-right, pips, court cards, and card backs, in several visual styles.

``render_face`` also returns the two corner-index boxes in card pixels, labelled the way the
Roboflow playing-cards dataset labels them (a box around rank and suit glyph).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from services.core.cards import Card

PX_PER_MM = 4.0
CARD_MM = (63.0, 88.0)
CARD_PX = (int(CARD_MM[0] * PX_PER_MM), int(CARD_MM[1] * PX_PER_MM))  # (252, 352) w, h


@dataclass(frozen=True)
class Style:
    name: str
    paper: tuple[int, int, int]  # BGR
    red: tuple[int, int, int]
    black: tuple[int, int, int]
    font: int
    thickness: int
    index_height_mm: float
    court_frame: tuple[int, int, int]
    back: tuple[int, int, int]
    four_colour: bool = False  # diamonds blue, clubs green


STYLES: dict[str, Style] = {
    s.name: s for s in (
        Style("classic", (250, 250, 250), (30, 30, 200), (20, 20, 20), cv2.FONT_HERSHEY_DUPLEX, 3, 14.0,
              (40, 150, 210), (150, 60, 20)),
        Style("modern", (225, 240, 245), (40, 40, 215), (50, 35, 25), cv2.FONT_HERSHEY_SIMPLEX, 4, 15.0,
              (120, 60, 140), (40, 40, 160), four_colour=True),
        Style("serif", (240, 248, 255), (20, 0, 170), (0, 0, 0), cv2.FONT_HERSHEY_TRIPLEX, 3, 13.0,
              (30, 110, 30), (90, 110, 20)),
        Style("bold", (255, 255, 255), (0, 20, 230), (30, 30, 30), cv2.FONT_HERSHEY_SIMPLEX, 6, 16.0,
              (0, 160, 200), (20, 20, 20)),
        # never used for training: a deck the detector has not seen, for measuring generalisation
        Style("complex", (215, 235, 240), (70, 20, 150), (60, 40, 20), cv2.FONT_HERSHEY_COMPLEX, 2, 12.0,
              (140, 90, 40), (60, 120, 120)),
    )
}
HELD_OUT_STYLES = ("complex",)
STYLE_NAMES = tuple(name for name in STYLES if name not in HELD_OUT_STYLES)  # the training styles


def suit_colour(style: Style, suit: int) -> tuple[int, int, int]:
    if style.four_colour:
        return (style.black, (200, 110, 0), style.red, style.black)[suit] if suit != 0 else (20, 130, 20)
    return style.red if suit in (1, 2) else style.black


def _suit_polygons(suit: int, cx: float, cy: float, size: float) -> tuple[list[np.ndarray], list[tuple]]:
    """Polygons and circles (cx, cy, r) of a suit glyph of height ``size`` centred at (cx, cy)."""
    s = size / 2
    if suit == 1:  # diamond
        return [np.array([[cx, cy - s], [cx + 0.72 * s, cy], [cx, cy + s], [cx - 0.72 * s, cy]])], []
    if suit == 2:  # heart
        r = 0.5 * s
        tri = np.array([[cx - 2 * r + 0.05 * s, cy - 0.25 * s], [cx + 2 * r - 0.05 * s, cy - 0.25 * s], [cx, cy + s]])
        return [tri], [(cx - r, cy - 0.4 * s, r), (cx + r, cy - 0.4 * s, r)]
    if suit == 3:  # spade
        r = 0.45 * s
        tri = np.array([[cx - 2 * r + 0.03 * s, cy + 0.25 * s], [cx + 2 * r - 0.03 * s, cy + 0.25 * s], [cx, cy - s]])
        stem = np.array([[cx - 0.08 * s, cy + 0.2 * s], [cx + 0.08 * s, cy + 0.2 * s],
                         [cx + 0.35 * s, cy + s], [cx - 0.35 * s, cy + s]])
        return [tri, stem], [(cx - r, cy + 0.3 * s, r), (cx + r, cy + 0.3 * s, r)]
    r = 0.32 * s  # club
    stem = np.array([[cx - 0.08 * s, cy], [cx + 0.08 * s, cy], [cx + 0.35 * s, cy + s], [cx - 0.35 * s, cy + s]])
    return [stem], [(cx, cy - 0.55 * s, r), (cx - 0.58 * s, cy + 0.12 * s, r), (cx + 0.58 * s, cy + 0.12 * s, r)]


def draw_suit(img: np.ndarray, suit: int, cx: float, cy: float, size: float, colour, flip: bool = False) -> None:
    """Draw a suit glyph (``flip``: upside down) with anti-aliasing, supersampled 4x."""
    k = 4
    pad = int(size) + 4
    x0, y0 = int(cx) - pad, int(cy) - pad
    w = 2 * pad
    mask = np.zeros((w * k, w * k), np.uint8)
    lx, ly = (cx - x0) * k, (cy - y0) * k
    polys, circles = _suit_polygons(suit, lx, ly, size * k)
    for poly in polys:
        cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 255, cv2.LINE_AA)
    for ccx, ccy, r in circles:
        cv2.circle(mask, (int(ccx), int(ccy)), int(r), 255, -1, cv2.LINE_AA)
    if flip:
        mask = cv2.rotate(mask, cv2.ROTATE_180)
        # rotation keeps the glyph centred on the patch centre only if it was centred there
    mask = cv2.resize(mask, (w, w), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    _blend(img, mask, x0, y0, colour)


def _blend(img: np.ndarray, alpha: np.ndarray, x0: int, y0: int, colour) -> None:
    h, w = alpha.shape
    H, W = img.shape[:2]
    ax0, ay0 = max(0, -x0), max(0, -y0)
    bx0, by0 = max(0, x0), max(0, y0)
    bx1, by1 = min(W, x0 + w), min(H, y0 + h)
    if bx1 <= bx0 or by1 <= by0:
        return
    a = alpha[ay0:ay0 + by1 - by0, ax0:ax0 + bx1 - bx0, None]
    region = img[by0:by1, bx0:bx1].astype(np.float32)
    img[by0:by1, bx0:bx1] = (region * (1 - a) + np.array(colour, np.float32) * a).astype(np.uint8)


def _text_size(text: str, style: Style, height_px: float) -> tuple[float, tuple[int, int]]:
    (w, h), _ = cv2.getTextSize(text, style.font, 1.0, style.thickness)
    scale = height_px / h
    (w, h), _ = cv2.getTextSize(text, style.font, scale, style.thickness)
    return scale, (w, h)


def _draw_index(img: np.ndarray, card: Card, style: Style) -> tuple[float, float, float, float]:
    """Draw the top-left corner index; return its box (x1, y1, x2, y2) in card pixels."""
    colour = suit_colour(style, card.suit)
    rank_h = style.index_height_mm * PX_PER_MM * 0.55
    text = card.rank_text
    scale, (tw, th) = _text_size(text, style, rank_h)
    squeeze = 0.72 if len(text) == 2 else 1.0  # "10" is drawn condensed
    margin = 2.2 * PX_PER_MM
    cx = margin + max(tw * squeeze, rank_h * 0.75) / 2
    top = 2.5 * PX_PER_MM
    layer = np.zeros((int(th * 2 + 20), int(tw + 20)), np.uint8)
    cv2.putText(layer, text, (10, int(th + 10)), style.font, scale, 255, style.thickness, cv2.LINE_AA)
    layer = cv2.resize(layer, (max(1, int(layer.shape[1] * squeeze)), layer.shape[0]), interpolation=cv2.INTER_AREA)
    _blend(img, layer.astype(np.float32) / 255, int(cx - layer.shape[1] / 2), int(top - 10), colour)
    suit_size = style.index_height_mm * PX_PER_MM * 0.38
    suit_cy = top + th + 0.9 * PX_PER_MM + suit_size / 2
    draw_suit(img, card.suit, cx, suit_cy, suit_size, colour)
    half_w = max(tw * squeeze, suit_size * 1.2) / 2
    pad = 0.6 * PX_PER_MM
    return (cx - half_w - pad, top - pad, cx + half_w + pad, suit_cy + suit_size / 2 + pad)


_PIP_ROWS = {  # rows of (column count) top to bottom, for the number cards
    2: [1, 1], 3: [1, 1, 1], 4: [2, 2], 5: [2, 1, 2], 6: [2, 2, 2], 7: [2, 1, 2, 2],
    8: [2, 2, 2, 2], 9: [2, 2, 1, 2, 2], 10: [2, 1, 2, 2, 1, 2],
}


def _draw_centre(img: np.ndarray, card: Card, style: Style) -> None:
    w, h = CARD_PX
    colour = suit_colour(style, card.suit)
    x0, x1 = 0.27 * w, 0.73 * w
    y0, y1 = 0.17 * h, 0.83 * h
    value = card.rank + 2
    if value == 14:
        draw_suit(img, card.suit, w / 2, h / 2, 0.3 * h, colour)
        return
    if value > 10:
        cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), style.court_frame, 3, cv2.LINE_AA)
        scale, (tw, th) = _text_size(card.rank_text, style, 0.22 * h)
        cv2.putText(img, card.rank_text, (int(w / 2 - tw / 2), int(h * 0.47)), style.font, scale,
                    style.court_frame, style.thickness + 2, cv2.LINE_AA)
        draw_suit(img, card.suit, w / 2, h * 0.64, 0.16 * h, colour)
        return
    rows = _PIP_ROWS[value]
    size = 0.11 * h
    for r, count in enumerate(rows):
        cy = y0 + size / 2 + (y1 - y0 - size) * r / max(1, len(rows) - 1)
        xs = [w / 2] if count == 1 else [x0 + size / 2, x1 - size / 2]
        for cx in xs:
            draw_suit(img, card.suit, cx, cy, size, colour, flip=cy > h / 2)


def _rounded_mask(w: int, h: int, radius: int) -> np.ndarray:
    mask = np.zeros((h, w), np.uint8)
    cv2.rectangle(mask, (radius, 0), (w - radius, h), 255, -1)
    cv2.rectangle(mask, (0, radius), (w, h - radius), 255, -1)
    for cx, cy in ((radius, radius), (w - radius, radius), (radius, h - radius), (w - radius, h - radius)):
        cv2.circle(mask, (cx, cy), radius, 255, -1, cv2.LINE_AA)
    return mask


@lru_cache(maxsize=None)
def card_mask() -> np.ndarray:
    """The rounded-corner outline of a card, 255 inside."""
    return _rounded_mask(*CARD_PX, radius=int(3 * PX_PER_MM))


@lru_cache(maxsize=256)
def _render_face_cached(card: Card, style_name: str) -> tuple[np.ndarray, tuple]:
    style = STYLES[style_name]
    w, h = CARD_PX
    img = np.full((h, w, 3), style.paper, np.uint8)
    cv2.rectangle(img, (2, 2), (w - 3, h - 3), tuple(int(c * 0.8) for c in style.paper), 1, cv2.LINE_AA)
    _draw_centre(img, card, style)
    box = _draw_index(img, card, style)
    img = cv2.rotate(img, cv2.ROTATE_180)
    _draw_index(img, card, style)
    img = cv2.rotate(img, cv2.ROTATE_180)
    x1, y1, x2, y2 = box
    boxes = (box, (w - x2, h - y2, w - x1, h - y1))
    img[card_mask() == 0] = 0
    return img, boxes


def render_face(card: Card, style: str = "classic") -> tuple[np.ndarray, tuple]:
    """A card face (BGR, CARD_PX) and its two corner-index boxes ``((x1, y1, x2, y2), ...)``."""
    img, boxes = _render_face_cached(card, style)
    return img.copy(), boxes


@lru_cache(maxsize=8)
def render_back(style: str = "classic") -> np.ndarray:
    s = STYLES[style]
    w, h = CARD_PX
    img = np.full((h, w, 3), (245, 245, 245), np.uint8)
    inner = np.full((h - 24, w - 24, 3), s.back, np.uint8)
    for k in range(-h, w, 14):
        cv2.line(inner, (k, 0), (k + h, h), (255, 255, 255), 2, cv2.LINE_AA)
        cv2.line(inner, (k + h, 0), (k, h), (255, 255, 255), 2, cv2.LINE_AA)
    img[12:-12, 12:-12] = inner
    img[card_mask() == 0] = 0
    return img
