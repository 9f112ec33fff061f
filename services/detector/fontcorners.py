"""Corner crops of indices typeset with this machine's fonts: training data of the corner
classifier beyond the glyphs of the decks it has (``poker-detector corners synth --fonts N``).

A deck never seen draws its ranks in its own typeface and its suits in its own shapes; the decks
on hand give the classifier a few dozen of each. Here each crop is a card corner made up afresh:
the rank in one of the installed fonts (serif, sans, mono, narrow, bold, italic; "10" squeezed as
decks squeeze it), the suit a font's suit sign or a shape drawn from parameters (heart lobes,
diamond sides, spade and club stems), sized and spaced as printed decks size them, in black or red
ink on paper, sometimes beside a frame line, a large pip or a picture's edge; then seen as the rack
photo sees a corner (:func:`.cornerdata.view_corner`).
"""
from __future__ import annotations

import sys
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.core.cards import DETECTOR_CLASSES
from services.core.errors import ConfigError
from services.core import optics
from .boxes import box_crop
from .cornerdata import fine_px_per_mm, jittered, view_corner, _write_part
from .corners import BOX_VIEW, INDEX_VIEW, View

FONT_DIRS = ("/usr/share/fonts", "/usr/local/share/fonts")
NOT_TEXT = ("math", "symbol", "d050000l", "dingbat", "emoji", "keyboard", "initials")  # font files whose letters are not letters
RANKS = ("A", "2", "3", "4", "5", "6", "7", "8", "9", "10", "J", "Q", "K")
SUIT_SIGNS = {"S": "\u2660", "H": "\u2665", "D": "\u2666", "C": "\u2663"}
SWAPPED_SIGNS = ("FreeSerifBold.", "FreeSerifBoldItalic.")  # GNU FreeFont: these draw the spade at U+2663 and the club at U+2660
DRAW = 4  # drawn at four times the fine scale, then area-averaged down
CORNER_MM = (36.0, 52.0)  # the part of the card drawn: every crop around an index lies inside it


def font_files(dirs=FONT_DIRS) -> list[Path]:
    """The text fonts (.ttf, .otf) under ``dirs``."""
    files = sorted(p for d in dirs for ext in ("*.ttf", "*.otf") for p in Path(d).rglob(ext)
                   if not any(word in p.name.lower() for word in NOT_TEXT))
    if not files:
        raise ConfigError(f"no text fonts (.ttf, .otf) under {', '.join(dirs)}: install some "
                          "(Debian: fonts-dejavu-core fonts-liberation fonts-freefont-ttf fonts-urw-base35)")
    return files


@lru_cache(maxsize=None)
def _font(path: str, size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.truetype(path, size)


def _glyph_mask(text: str, path: str, size: int = 96) -> np.ndarray | None:
    """The ink of ``text`` in the font, cut to its box; None where the font draws nothing."""
    font = _font(path, size)
    left, top, right, bottom = font.getbbox(text)
    if right <= left or bottom <= top:
        return None
    image = Image.new("L", (right - left + 4, bottom - top + 4))
    ImageDraw.Draw(image).text((2 - left, 2 - top), text, font=font, fill=255)
    mask = np.asarray(image)
    ys, xs = np.nonzero(mask > 40)
    return mask[ys.min():ys.max() + 1, xs.min():xs.max() + 1] if len(ys) else None


def _draws_apart(path: Path, texts: tuple[str, ...]) -> bool:
    """Whether the font draws each of ``texts`` as a shape of its own, none of them the box it
    draws for a code point no font has (its "missing" glyph)."""
    masks = [_glyph_mask(text, str(path)) for text in texts]
    if any(m is None for m in masks):
        return False
    shapes = {cv2.resize(m, (16, 16)).tobytes() for m in masks}
    missing = _glyph_mask("\U000F0000", str(path))
    return len(shapes) == len(texts) and (missing is None or cv2.resize(missing, (16, 16)).tobytes() not in shapes)


@lru_cache(maxsize=None)
def font_families(files: tuple[Path, ...]) -> tuple[tuple[Path, ...], ...]:
    """The fonts among ``files`` that draw the 13 ranks as 13 shapes, none their "missing" box,
    grouped by family. A crop's font is picked family first: one family installed as 38 files is
    then no likelier than another installed as one."""
    families: dict[str, list[Path]] = {}
    for path in files:
        family = _font(str(path), 96).getname()[0]
        if _draws_apart(path, RANKS) and not any(word in family.lower() for word in NOT_TEXT):
            families.setdefault(family, []).append(path)
    if not families:
        raise ConfigError(f"none of the {len(files)} fonts draws the 13 ranks")
    return tuple(tuple(f) for _, f in sorted(families.items()))


@lru_cache(maxsize=None)
def suit_fonts(files: tuple[Path, ...]) -> tuple[Path, ...]:
    """The fonts among ``files`` that draw the four suit signs as four different shapes (and not
    swapped, as SWAPPED_SIGNS are)."""
    return tuple(p for p in files if not p.name.startswith(SWAPPED_SIGNS) and _draws_apart(p, tuple(SUIT_SIGNS.values())))


def drawn_suit(suit: str, size_px: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A suit sign drawn from random proportions: uint8 mask of ``size_px`` (w, h)."""
    w, h = size_px
    t = np.linspace(0, 2 * np.pi, 200)
    if suit in "HS":  # the heart curve, its lobes rounder or flatter; the spade is one upside down
        k = rng.uniform(2.4, 3.4)
        x = np.sign(np.sin(t)) * np.abs(np.sin(t)) ** k
        y = -(13 * np.cos(t) - rng.uniform(3.5, 6.5) * np.cos(2 * t) - 2 * np.cos(3 * t) - np.cos(4 * t)) / 17
        shape = [np.stack([x, y], 1)]
        if suit == "S":
            shape = [shape[0] * [1, -1]]
    elif suit == "D":  # a rhombus, its sides straight or drawn in
        q = rng.uniform(0.55, 1.0)
        x, y = np.sign(np.cos(t)) * np.abs(np.cos(t)) ** (2 / q), np.sign(np.sin(t)) * np.abs(np.sin(t)) ** (2 / q)
        shape = [np.stack([x, y], 1)]
    else:  # three leaves
        r = rng.uniform(0.26, 0.34)
        d = rng.uniform(0.75, 1.0) * r
        circle = np.stack([np.cos(t), np.sin(t)], 1) * r
        shape = [circle + [0, -0.55 + r], circle + [-d * 1.15, 0.1], circle + [d * 1.15, 0.1],
                 np.array([[-0.15, 0.05], [0.15, 0.05], [0, -0.2]])]
    stem = suit in "SC"
    fine = np.zeros((h * 2, w * 2), np.uint8)
    body_h = 2 * h * (rng.uniform(0.72, 0.85) if stem else 1.0)
    for part in shape:
        lo, hi = np.concatenate(shape).min(0), np.concatenate(shape).max(0)
        points = (part - lo) / (hi - lo) * [2 * w - 1, body_h - 1]
        cv2.fillPoly(fine, [np.round(points).astype(np.int32)], 255, cv2.LINE_AA)
    if stem:
        half = rng.uniform(0.12, 0.25) * 2 * w
        neck = rng.uniform(0.02, 0.06) * 2 * w
        base = np.array([[w - neck, body_h * 0.8], [w + neck, body_h * 0.8], [w + half, 2 * h - 1], [w - half, 2 * h - 1]])
        cv2.fillPoly(fine, [np.round(base).astype(np.int32)], 255, cv2.LINE_AA)
    return cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA)


def _fit(mask: np.ndarray, w: int, h: int) -> np.ndarray:
    return cv2.resize(mask, (max(1, w), max(1, h)), interpolation=cv2.INTER_AREA)


def _paste(canvas: np.ndarray, mask: np.ndarray, x: int, y: int, colour) -> None:
    """Ink ``colour`` through ``mask`` onto ``canvas`` at (x, y), cut to the canvas."""
    h, w = mask.shape
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, canvas.shape[1]), min(y + h, canvas.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    a = mask[y0 - y:y1 - y, x0 - x:x1 - x, None] / 255.0
    canvas[y0:y1, x0:x1] = canvas[y0:y1, x0:x1] * (1 - a) + np.asarray(colour, np.float32) * a


def typeset_corner(card: str, fonts: tuple[tuple[Path, ...], ...], signs: tuple[Path, ...], rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A card's top-left corner with its index made up from ``fonts`` (families, as
    :func:`font_families` groups them; suit signs from
    ``signs``, or drawn): BGR image and alpha at the index view's fine scale, and the index's box (x1, y1,
    x2, y2 px)."""
    mm = fine_px_per_mm(INDEX_VIEW) * DRAW
    rank, suit = card[:-1], card[-1]
    size = (int(CORNER_MM[0] * mm), int(CORNER_MM[1] * mm))
    paper = rng.uniform(215, 255) - rng.uniform(0, 25, 3) * rng.random()
    canvas = np.empty((size[1], size[0], 3), np.float32)
    canvas[:] = paper
    red = suit in "HD"
    ink = (rng.uniform(0, 70), rng.uniform(0, 50), rng.uniform(160, 240)) if red else (rng.uniform(0, 60),) * 3

    family = fonts[int(rng.integers(len(fonts)))]
    font = str(family[int(rng.integers(len(family)))])
    rank_mask = _glyph_mask(rank, font, 160)
    rank_h = rng.uniform(5.0, 11.0) * mm
    squeeze = rng.uniform(0.45, 0.85) if rank == "10" else rng.uniform(0.8, 1.15)
    rank_w = rank_mask.shape[1] / rank_mask.shape[0] * rank_h * squeeze
    rank_mask = _fit(rank_mask, int(rank_w), int(rank_h))

    suit_h = rank_h * rng.uniform(0.5, 1.0)
    if signs and rng.random() < 0.5:
        sign = _glyph_mask(SUIT_SIGNS[suit], str(signs[int(rng.integers(len(signs)))]), 160)
        suit_mask = _fit(sign, int(sign.shape[1] / sign.shape[0] * suit_h), int(suit_h))
    else:
        suit_mask = drawn_suit(suit, (int(suit_h * rng.uniform(0.8, 1.05)), int(suit_h)), rng)

    x0, y0 = rng.uniform(1.0, 5.0) * mm, rng.uniform(1.5, 6.0) * mm
    width = max(rank_mask.shape[1], suit_mask.shape[1])
    gap = rng.uniform(0.2, 2.5) * mm
    centred = rng.random() < 0.7
    rank_x = x0 + (width - rank_mask.shape[1]) / 2 if centred else x0
    suit_x = x0 + (width - suit_mask.shape[1]) / 2 if centred else x0
    suit_y = y0 + rank_mask.shape[0] + gap
    _paste(canvas, rank_mask, int(rank_x), int(y0), ink)
    _paste(canvas, suit_mask, int(suit_x), int(suit_y), ink)
    right, bottom = x0 + width, suit_y + suit_mask.shape[0]
    _clutter(canvas, right, suit, ink, mm, rng)

    alpha = np.zeros(size[::-1], np.uint8)
    radius = int(rng.uniform(2.0, 4.5) * mm)
    cv2.rectangle(alpha, (radius, 0), (size[0], size[1]), 255, -1)
    cv2.rectangle(alpha, (0, radius), (size[0], size[1]), 255, -1)
    cv2.circle(alpha, (radius, radius), radius, 255, -1, cv2.LINE_AA)
    fine_size = (size[0] // DRAW, size[1] // DRAW)
    image = cv2.resize(canvas, fine_size, interpolation=cv2.INTER_AREA).clip(0, 255).astype(np.uint8)
    alpha = cv2.resize(alpha, fine_size, interpolation=cv2.INTER_AREA)
    return image, alpha, np.array([x0, y0, right, bottom]) / DRAW


def _clutter(canvas: np.ndarray, index_right: float, suit: str, ink, mm: float, rng: np.random.Generator) -> None:
    """What prints beside a corner index: a frame line, a large pip, the edge of a picture."""
    h, w = canvas.shape[:2]
    if rng.random() < 0.35:  # a frame line right of the index (and under it, further down)
        x = int(index_right + rng.uniform(0.8, 4.0) * mm)
        colour = rng.uniform(0, 255, 3)
        thick = max(1, int(rng.uniform(0.15, 0.7) * mm))
        top = int(rng.uniform(2.0, 8.0) * mm)
        cv2.rectangle(canvas, (x, top), (w + 100, h + 100), colour.tolist(), thick, cv2.LINE_AA)
    if rng.random() < 0.35:  # a large pip, as on number cards
        pip_h = int(rng.uniform(8.0, 16.0) * mm)
        pip = drawn_suit(suit, (int(pip_h * rng.uniform(0.8, 1.0)), pip_h), rng)
        _paste(canvas, pip, int(index_right + rng.uniform(1.5, 6.0) * mm), int(rng.uniform(3.0, 30.0) * mm), ink)
    if rng.random() < 0.2:  # a court picture's coloured edge
        x = int(index_right + rng.uniform(1.5, 5.0) * mm)
        y = int(rng.uniform(3.0, 12.0) * mm)
        for _ in range(int(rng.integers(3, 8))):
            points = np.stack([rng.uniform(x, w, 5), rng.uniform(y, h, 5)], 1).astype(np.int32)
            cv2.fillPoly(canvas, [points], rng.uniform(0, 255, 3).tolist(), cv2.LINE_AA)


def font_crop(card: str, fonts: tuple[tuple[Path, ...], ...], signs: tuple[Path, ...], rng: np.random.Generator) -> np.ndarray:
    """One crop of ``card`` typeset afresh (:func:`typeset_corner`), as the rack photo shows it."""
    image, alpha, box = typeset_corner(card, fonts, signs, rng)
    return view_corner(image, alpha, (box[:2] + box[2:]) / 2, rng)


def font_box_crop(card: str, fonts: tuple[tuple[Path, ...], ...], signs: tuple[Path, ...], rng: np.random.Generator) -> np.ndarray:
    """One crop of the box view of ``card`` typeset afresh: the corner turned and sized as a
    scene's cards are (most nearly upright, some upside down, the rest at any angle; the index's
    longer side 20-65 px), on a random ground, lit and noised, cut about its box as a detector
    would have found it (:func:`.cornerdata.jittered`)."""
    image, alpha, box = typeset_corner(card, fonts, signs, rng)
    turn = rng.random()
    if turn < 0.6:  # nearly upright, a quarter of these upside down
        angle = rng.normal(0, 3) + (180 if turn < 0.15 else 0)
    else:
        angle = rng.uniform(-180, 180)
    side = rng.uniform(20, 65)
    centre = (box[:2] + box[2:]) / 2
    canvas_px = int(4 * side)
    matrix = cv2.getRotationMatrix2D(tuple(float(c) for c in centre), angle, side / (box[2:] - box[:2]).max())
    matrix[:, 2] += canvas_px / 2 - centre
    ground = np.full((canvas_px, canvas_px, 3), rng.uniform(0, 255, 3), np.float32)
    card_px = cv2.warpAffine(image, matrix, (canvas_px, canvas_px), flags=cv2.INTER_LINEAR).astype(np.float32)
    mask = cv2.warpAffine(alpha, matrix, (canvas_px, canvas_px), flags=cv2.INTER_LINEAR)[..., None] / 255.0
    scene = optics.realistic(rng, (card_px * mask + ground * (1 - mask)).astype(np.uint8))
    quad = cv2.transform(np.float32([[[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]]]), matrix)[0]
    return box_crop(scene, jittered(np.concatenate([quad.min(0), quad.max(0)]), rng))


FONT_CROPS = {INDEX_VIEW.name: font_crop, BOX_VIEW.name: font_box_crop}


def write_font_crops(out: str | Path, count: int, seed: int, progress: bool = True, view: View = INDEX_VIEW) -> Path:
    """``count`` typeset crops of ``view`` (the index view, or the box view), every card alike
    often, in the parts layout of the twin's crops."""
    if view.name not in FONT_CROPS:
        raise ConfigError(f"typeset crops are of the {' and '.join(FONT_CROPS)} views, not {view.name}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = tuple(font_files())
    fonts, signs = font_families(files), suit_fonts(files)
    rng = np.random.default_rng(seed)
    crops, classes = [], []
    for k in range(count):
        cls = int(rng.integers(len(DETECTOR_CLASSES)))
        crops.append(FONT_CROPS[view.name](DETECTOR_CLASSES[cls], fonts, signs, rng))
        classes.append(cls)
        if progress and (k + 1) % 500 == 0:
            print(f"\rtypeset crops {k + 1}/{count} ({sum(map(len, fonts))} fonts of {len(fonts)} families, {len(signs)} with suit signs)",
                  end="", file=sys.stderr, flush=True)
    _write_part(out, 0, crops, classes, ["typeset"] * count, view)
    if progress:
        print(file=sys.stderr)
    return out
