"""Loose cards seen from above: the outline of each card back against the table cloth in a
photo of the deal area, overlaps split, and which cards lie on top (nothing on them), each
with its centre and yaw in the base frame.

The photo is first mapped through the camera model onto the table plane (a top-down picture,
MM_PER_PX a pixel), where every card is its true size. The cloth's colour is read just outside
the deal area. A card back is a coloured printed pattern inside a light border (most decks' backs,
and the twin's), in another hue than the cloth: every pattern region is one card's, the border
keeps the regions of overlapping cards apart. A region that is a whole card's inner rectangle
belongs to a card nothing covers; any other region is the visible part of a covered card. Not
told apart: a card lying over another by no more than its own border and up to 2 mm of the
other's pattern (MISSING_MM2, EDGE_MM).

Pure image geometry (OpenCV, numpy): no Zenoh, no simulator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera_model import CameraModel
from .cell import CARD_H, CARD_T, CARD_W, Geometry, card_outline

MM_PER_PX = 0.5
CLOTH_RING_MM = (3.0, 9.0)  # the band outside the deal area the cloth's colour is read from
CLOTH_DISTANCE = 30.0  # Lab distance from the cloth beyond which a pixel is a card's
BORDER_MM = (0.5, 8.0)  # a card back's light border: what a whole inner rectangle leaves of the card
SIZE_TOLERANCE_MM = 2.5  # how far a whole inner rectangle's border may differ between its width and its height (x2)
WHOLE_FILL = 0.93  # a region filling this share of its rectangle is a whole one
MISSING_MM2 = 10.0  # ... and lacking no more than this inside its rectangle (a corner under another card)
EDGE_MM = 1.0  # the band inside a rectangle's edge not counted as missing (the outline's own pixel steps)
MIN_REGION_MM2 = 60.0  # smaller regions are specks, not a card's visible part
PATTERN_CHROMA = 12.0  # Lab chroma of the back's printed ink, at least (its light border has next to none)
INK_WINDOW_PX = (5, 5)  # the pattern is where its ink covers INK_DENSITY of this window (a hatch line's gap
INK_DENSITY = 0.4  # is narrower, the border wider)


@dataclass(frozen=True)
class LooseCard:
    x: float  # base frame, mm: the card's centre (for a covered card, its visible part's)
    y: float
    yaw_deg: float  # the card's width direction, -90..90 (a back is the same half a turn round)
    top: bool  # nothing lies on it: its whole back is seen
    visible_mm2: float  # how much of its back is seen
    outline: np.ndarray  # [N, 2] base mm: the whole card (top) or the visible region's outline

    def to_json(self) -> dict:
        return {"x": round(self.x, 2), "y": round(self.y, 2), "yaw_deg": round(self.yaw_deg, 2), "top": self.top,
                "visible_mm2": round(self.visible_mm2, 1)}


@dataclass(frozen=True)
class TableView:
    cards: list[LooseCard]  # cards on top first, the surest first
    picture: np.ndarray  # the top-down picture with the outlines drawn (BGR)

    @property
    def tops(self) -> list[LooseCard]:
        return [c for c in self.cards if c.top]


def top_down(photo: np.ndarray, model: CameraModel, tcp: np.ndarray, g: Geometry, margin_mm: float = 20.0):
    """The photo mapped onto the table plane around the deal area: (picture, origin (x, y) mm of
    its pixel (0, 0)); picture pixel (c, r) is base (x0 + c MM_PER_PX, y0 + r MM_PER_PX)."""
    (cx, cy), (w, h) = g.config.deal_centre, g.config.deal_size
    origin = (cx - w / 2 - margin_mm, cy - h / 2 - margin_mm)
    size = (int(round((w + 2 * margin_mm) / MM_PER_PX)), int(round((h + 2 * margin_mm) / MM_PER_PX)))
    H = model.table_homography(tcp, g.config.table_z + CARD_T, origin, MM_PER_PX)
    picture = cv2.warpPerspective(model.undistort(photo), H, size, flags=cv2.INTER_LINEAR)
    return picture, origin


def find_cards(photo: np.ndarray, model: CameraModel, tcp: np.ndarray, g: Geometry) -> TableView:
    """Every card back seen in a photo of the deal area taken at TCP pose ``tcp``."""
    picture, (x0, y0) = top_down(photo, model, tcp, g)
    lab = cv2.cvtColor(picture, cv2.COLOR_BGR2LAB).astype(np.float32)
    px = 1.0 / MM_PER_PX
    (cx, cy), (w, h) = g.config.deal_centre, g.config.deal_size
    cols, rows = np.meshgrid(np.arange(picture.shape[1]) * MM_PER_PX + x0, np.arange(picture.shape[0]) * MM_PER_PX + y0)
    outside = np.maximum(np.abs(cols - cx) - w / 2, np.abs(rows - cy) - h / 2)
    ring = (outside >= CLOTH_RING_MM[0]) & (outside <= CLOTH_RING_MM[1])
    cloth = np.median(lab[ring], axis=0)
    card = (np.linalg.norm(lab - cloth, axis=2) > CLOTH_DISTANCE) & (outside <= 0)
    # the pattern's ink is coloured (the border is not), in another hue than the cloth (whose colour
    # also tints the pixels where a card's edge meets it); where its ink is dense is the pattern
    tint = lab[..., 1:] - 128.0
    cloth_tint = (cloth[1:] - 128.0) / max(float(np.linalg.norm(cloth[1:] - 128.0)), 1e-6)
    chroma = np.linalg.norm(tint, axis=2)
    ink = (card & (chroma >= PATTERN_CHROMA) & (tint @ cloth_tint < 0.5 * chroma)).astype(np.float32)
    pattern = (cv2.blur(ink, INK_WINDOW_PX) >= INK_DENSITY).astype(np.uint8)
    pattern = cv2.morphologyEx(pattern, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(pattern, connectivity=4)
    found = []
    for k in range(1, count):
        area_mm2 = stats[k, cv2.CC_STAT_AREA] * MM_PER_PX ** 2
        if area_mm2 < MIN_REGION_MM2:
            continue
        contours, _ = cv2.findContours((labels == k).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        contour = max(contours, key=len).reshape(-1, 2).astype(np.float64)
        rect = cv2.minAreaRect(contour.astype(np.float32))
        (rc, rr), (rect_w, rect_h) = rect[0], rect[1]
        corners = cv2.boxPoints(rect)
        edges = [corners[1] - corners[0], corners[2] - corners[1]]
        short = min(edges, key=lambda e: np.hypot(*e))  # the card's width runs along the shorter side
        angle = math.degrees(math.atan2(short[1], short[0]))  # picture axes run along base x and y
        rw, rh = sorted((rect_w, rect_h))
        fill = cv2.contourArea(contour.astype(np.float32)) / max(rect_w * rect_h, 1.0)  # holes in the pattern aside
        missing = _missing_mm2(contour, rect, labels.shape)
        rw, rh = (rw + 1) * MM_PER_PX, (rh + 1) * MM_PER_PX  # the contour runs through the edge pixels' centres
        border_w, border_h = (CARD_W - rw) / 2, (CARD_H - rh) / 2
        whole = (BORDER_MM[0] <= border_w <= BORDER_MM[1] and abs(border_w - border_h) * 2 <= SIZE_TOLERANCE_MM
                 and fill >= WHOLE_FILL and missing <= MISSING_MM2)
        base = contour * MM_PER_PX + (x0, y0)
        x, y = rc * MM_PER_PX + x0, rr * MM_PER_PX + y0
        yaw = (angle + 90.0) % 180.0 - 90.0
        if whole:
            found.append((fill, LooseCard(float(x), float(y), yaw, True, CARD_W * CARD_H, card_outline(x, y, yaw))))
        else:
            mx, my = base.mean(axis=0)
            found.append((-1.0 + fill, LooseCard(float(mx), float(my), yaw, False, area_mm2, base)))
    cards = [c for _, c in sorted(found, key=lambda f: -f[0])]
    return TableView(cards, _draw(picture, cards, (x0, y0), px))


def _missing_mm2(contour: np.ndarray, rect, shape) -> float:
    """How much of ``rect`` (a minAreaRect), EDGE_MM in from its edges, the region lacks."""
    region = np.zeros(shape, np.uint8)
    cv2.drawContours(region, [contour.astype(np.int32)], -1, 1, -1)
    (cx, cy), (w, h), angle = rect
    edge = 2 * EDGE_MM / MM_PER_PX
    inner = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(inner, cv2.boxPoints(((cx, cy), (max(w - edge, 1), max(h - edge, 1)), angle)).astype(np.int32), 1)
    missing = cv2.morphologyEx(inner & (1 - region), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))  # not the outline's pixel steps
    return float(np.count_nonzero(missing)) * MM_PER_PX ** 2


def _draw(picture: np.ndarray, cards: list[LooseCard], origin, px: float) -> np.ndarray:
    """The found outlines on the top-down picture: cards on top green (numbered, the first to be
    picked thicker, its suction point marked), covered cards' visible parts orange."""
    out = picture.copy()
    to_px = lambda pts: np.round((np.asarray(pts) - origin) * px).astype(np.int32)  # noqa: E731
    for card in cards:
        if not card.top:
            cv2.polylines(out, [to_px(card.outline)], True, (0, 140, 255), 2, cv2.LINE_AA)
    for k, card in enumerate(c for c in cards if c.top):
        cv2.polylines(out, [to_px(card.outline)], True, (40, 220, 40), 4 if k == 0 else 2, cv2.LINE_AA)
        centre = tuple(int(v) for v in to_px([card.x, card.y]))
        cv2.drawMarker(out, centre, (0, 0, 255) if k == 0 else (40, 220, 40), cv2.MARKER_CROSS, 18, 2)
        cv2.putText(out, str(k + 1), (centre[0] + 8, centre[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 255), 2)
    return out
