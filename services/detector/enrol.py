"""Enrolling a user's own deck from photos: ``poker-detector enrol --photos DIR --out DECK_DIR``.

Each photo holds one card (named by the card: ``AS.jpg``, ``10h.png``, any case) or several
(a sheet of cards on the table, with ``NAME.txt`` beside ``NAME.jpg`` naming them in reading
order: rows top to bottom, each left to right). In each photo the cards are found by their sharp outlines
(shadows and glare on the table are soft), each outline's four sides are fitted as lines and their crossings taken as the card's corners, the face is
rectified to 63 x 88 mm at ``PX_PER_MM``, turned so its index is top-left, and its index box
found. The deck folder is written whole or not at all, with ``index.json`` recording where each
face came from and ``contact-sheet.png`` showing the 52 faces with their boxes.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from services.core.cards import full_deck, parse_card
from services.core.decks import FACE_PX, DeckError, even_light, face_mask, find_index_glyphs, rectify, write_deck
from services.core.errors import CardError

PHOTO_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp"}
MIN_CARD_FRACTION = 0.004  # an outline smaller than this share of the photo is not a card
STEP_SHARE = 0.25  # of a side's strongest colour step (log colour): weaker ones are the felt's grain
OUTWARD_PX = 8.0  # how far outside its outline a side's edge is looked for (the outline misses a dark border on dark felt)
CLIMB_SAMPLES = 4  # an edge's peak lies within 1 px of its outer tail; further in is a frame printed near it


def _outline_mask(image: np.ndarray) -> np.ndarray:
    """255 inside every closed sharp outline of the photo. A card's edge is sharp where shadows and
    glare on the table are soft, so edges find cards where colour thresholds would find shadows."""
    blurred = cv2.GaussianBlur(image, (3, 3), 0)
    edges = np.max([cv2.Canny(blurred[..., c], 80, 200) for c in range(3)], 0)
    edges = cv2.dilate(edges, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    h, w = edges.shape
    inside = [c for c in contours if c[:, 0, 0].min() > 1 and c[:, 0, 1].min() > 1
              and c[:, 0, 0].max() < w - 2 and c[:, 0, 1].max() < h - 2]  # cut by the photo's edge: not whole
    mask = np.zeros((h, w), np.uint8)
    cv2.drawContours(mask, inside, -1, 255, -1)
    return cv2.erode(mask, np.ones((3, 3), np.uint8))


def _sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at (x, y) points of any shape."""
    flat = points.reshape(-1, 2).astype(np.float32)
    out = cv2.remap(image, flat[:, 0].reshape(1, -1), flat[:, 1].reshape(1, -1), cv2.INTER_LINEAR)
    return out.reshape(*points.shape[:-1], *image.shape[2:])


def _refine(image: np.ndarray, p: np.ndarray, d: np.ndarray, length: float, centre: np.ndarray):
    """A side's line moved onto the card's edge near it (4 px inside to ``OUTWARD_PX`` outside),
    along its middle: the peak of the outermost strong step of log colour (a frame printed near the
    edge makes an inner one; in log colour a dark border on a dark table is a step too), or the outer
    side of a thin dark outline printed on the edge, where the table is nearly as dark."""
    normal = np.array([-d[1], d[0]])
    normal = normal if (p - centre) @ normal > 0 else -normal
    along = np.linspace(-0.35, 0.35, 40)[:, None] * length * d + p
    offsets = np.arange(-4, OUTWARD_PX + 0.01, 0.25)
    spread = np.arange(-2, 2.01)[:, None, None, None] * d  # each profile the mean of 5, 1 px apart along the side
    profile = _sample(image, along[None, :, None, :] + offsets[None, None, :, None] * normal + spread).mean(0)
    step = np.abs(np.diff(profile, axis=1)).sum(-1)  # 40 x (offsets - 1), inside to outside
    strong = step >= STEP_SHARE * step.max(1, keepdims=True)
    outermost = step.shape[1] - 1 - strong[:, ::-1].argmax(1)
    peaks = np.array([_step_peak(row, j) for row, j in zip(step, outermost)]) + 0.5  # in samples of ``profile``
    candidates = _edge_candidates(profile.max(-1), peaks)
    return _robust_line(along[:, None] + (offsets[0] + 0.25 * candidates)[..., None] * normal)


def _edge_candidates(value: np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Where each of a side's samples may put the card's edge (samples x 2, in profile samples; nan:
    none): its step, or past a dark outline printed on the card's edge where it sees one just
    outside the step; and where it did not but others saw the outline from about the same step (the
    table as dark as the outline there), as far past it as they went."""
    past = np.array([_past_outline(v, k) for v, k in zip(value, peaks)])
    seen = np.isfinite(past)
    other = np.full_like(peaks, np.nan)
    if seen.sum() >= 3:
        inner = ~seen & (np.abs(peaks - np.median(peaks[seen])) <= 3)
        other[inner] = peaks[inner] + np.median(past[seen] - peaks[seen])
    return np.stack([np.where(seen, past, peaks), other], 1)


OUTLINE_SAMPLES = 12  # 3 px: how far outside a step an outline printed on the card's edge may lie
OUTLINE_DARKER = 0.12  # log colour: how much darker than the table beyond it an outline is, and than the card inside
OUTLINE_AT = 0.3  # of the way from the outline's darkest to the table: its outer side (blur lifts a thin line's darkest)


def _past_outline(value: np.ndarray, k: float) -> float:
    """The card's edge (in samples) from the step at ``k``: where a dark outline printed on the
    card's edge lies just outside that step, darker than the table beyond it, the edge is the
    outline's outer side."""
    i = int(round(k))
    band = value[i:i + OUTLINE_SAMPLES + 1]
    if len(band) < 2:
        return np.nan
    m = i + int(np.argmin(band))
    beyond = value[m + 6:m + 17]
    if len(beyond) < 6:
        return np.nan
    table, low = float(np.median(beyond)), float(value[m])
    dip = m >= i + 3 and min(value[i], table) - low >= OUTLINE_DARKER
    if not dip or value[m + 6] < table - 0.25 * (table - low):  # no outline, or the table still darkening: a shadow
        return np.nan
    level = low + OUTLINE_AT * (table - low)
    for j in range(m, m + 6):
        if value[j + 1] >= level:
            return j + (level - value[j]) / max(value[j + 1] - value[j], 1e-6)
    return np.nan


def _robust_line(candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line (point, unit direction) through most of a side's samples, each sample one or more
    candidate points (samples x k x 2, nan where none): of the lines through two candidates, the one
    with the least mean distance (capped at 1 px) to each sample's nearest candidate, then fitted to
    those near it. A side's samples can take a grain of the felt or a dark outline's inner step for
    the edge."""
    flat = candidates.reshape(-1, 2)
    ok = np.flatnonzero(np.isfinite(flat[:, 0]))
    i, j = (ok[k] for k in np.triu_indices(len(ok), 1))
    d = flat[j] - flat[i]
    normals = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    gaps = np.abs(np.einsum("lskc,lc->lsk", candidates[None] - flat[i][:, None, None], normals))  # lines x samples x k
    nearest = np.nanmin(np.where(np.isfinite(gaps), gaps, np.inf), 2)  # lines x samples
    line = np.argmin(np.minimum(nearest, 1.0).mean(1))
    pick = np.nanargmin(np.where(np.isfinite(gaps[line]), gaps[line], np.inf), 1)
    chosen, distance = candidates[np.arange(len(candidates)), pick], nearest[line]
    near = chosen[distance <= max(0.5, 2 * np.median(distance))]
    vx, vy, x0, y0 = cv2.fitLine(near.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
    return np.array([x0, y0]), np.array([vx, vy])


def _step_peak(step: np.ndarray, j: int) -> float:
    """Where a blurred edge's step peaks, to a fraction of a sample: climbed to from its outer tail
    (``j``, the first strong sample from outside), which alone would put the edge ~0.5 px outside."""
    tail = j
    while j > 0 and step[j - 1] > step[j] and tail - j < CLIMB_SAMPLES:
        j -= 1
    if j == 0 or j == len(step) - 1:
        return float(j)
    a, b, c = step[j - 1], step[j], step[j + 1]
    curvature = a - 2 * b + c
    return j + float(np.clip(0.5 * (a - c) / curvature, -1, 1)) if curvature < 0 else float(j)


def _fit_corners(contour: np.ndarray, image: np.ndarray) -> np.ndarray | None:
    """The four corners of a card outline: its sides fitted as lines, each moved onto the photo's
    edge to a fraction of a pixel, crossed."""
    hull = cv2.convexHull(contour)
    rough = cv2.approxPolyDP(hull, 0.03 * cv2.arcLength(hull, True), True).reshape(-1, 2).astype(np.float64)
    if len(rough) != 4:
        return None
    points = contour.reshape(-1, 2).astype(np.float64)
    smooth = np.log(cv2.GaussianBlur(image, (3, 3), 0).astype(np.float32) + 16)  # dark on dark is a step too
    lines = []
    for a, b in zip(rough, np.roll(rough, -1, 0)):
        side = b - a
        length = np.linalg.norm(side)
        t = (points - a) @ side / length ** 2
        rel = points - a
        off = np.abs(side[0] * rel[:, 1] - side[1] * rel[:, 0]) / length
        # the straight middle of the side; the rough corners may sit a few px off it (0.03 of the
        # perimeter is the polygon's tolerance), so its points are looked for within a tenth of its length
        near = points[(t > 0.15) & (t < 0.85) & (off < 0.1 * length)]
        if len(near) < 5:
            return None
        vx, vy, x0, y0 = cv2.fitLine(near.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
        mid = np.array([x0, y0]) + ((a + b) / 2 - [x0, y0]) @ np.array([vx, vy]) * np.array([vx, vy])
        lines.append(_refine(smooth, mid, np.array([vx, vy]), length, rough.mean(0)))
    corners = []
    for (p, d), (q, e) in zip(lines[-1:] + lines[:-1], lines):
        t = np.linalg.solve(np.stack([d, -e], 1), q - p)[0]
        corners.append(p + t * d)
    return np.array(corners)


def _order(corners: np.ndarray) -> np.ndarray:
    """Corners as top-left, top-right, bottom-right, bottom-left of an upright card (long side
    vertical), clockwise in the image; which short side is the top is settled by ``_upright``."""
    centre = corners.mean(0)
    angles = np.arctan2(corners[:, 1] - centre[1], corners[:, 0] - centre[0])
    c = corners[np.argsort(angles)]  # clockwise in image coordinates (y down)
    if np.linalg.norm(c[1] - c[0]) > np.linalg.norm(c[2] - c[1]):  # c0-c1 is a long side: start one later
        c = np.roll(c, -1, 0)
    return c


def _card_shaped(corners: np.ndarray) -> bool:
    sides = np.linalg.norm(corners - np.roll(corners, -1, 0), axis=1)
    short, long = (sides[0] + sides[2]) / 2, (sides[1] + sides[3]) / 2
    return 0.5 <= min(short, long) / max(short, long) <= 0.85


def find_cards(image: np.ndarray, count: int | None = None) -> list[np.ndarray]:
    """The corner quads (4 x 2, see ``_order``) of the cards in a photo, in reading order."""
    mask = _outline_mask(image)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    min_area = MIN_CARD_FRACTION * image.shape[0] * image.shape[1]
    quads = []
    for contour in sorted(contours, key=cv2.contourArea, reverse=True):
        if cv2.contourArea(contour) < min_area or (count is not None and len(quads) == count):
            break
        corners = _fit_corners(contour, image)
        if corners is not None and _card_shaped(corners):
            quads.append(_order(corners))
    return _reading_order(quads)


def _reading_order(quads: list[np.ndarray]) -> list[np.ndarray]:
    rows: list[list[np.ndarray]] = []
    for quad in sorted(quads, key=lambda q: q[:, 1].mean()):
        height = np.ptp(quad[:, 1])
        if rows and abs(quad[:, 1].mean() - rows[-1][0][:, 1].mean()) < 0.5 * height:
            rows[-1].append(quad)
        else:
            rows.append([quad])
    return [q for row in rows for q in sorted(row, key=lambda q: q[:, 0].mean())]


def _ink_at(face: np.ndarray, corner: str) -> float:
    h, w = face.shape[:2]
    zone = face[: h // 4, : w // 4] if corner == "top-left" else face[-(h // 4):, -(w // 4):]
    gray = cv2.cvtColor(zone, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return float((gray < np.median(gray) - 40).mean())


def _index_at_bottom_right(face: np.ndarray) -> bool:
    return _ink_at(face, "bottom-right") > 1.3 * _ink_at(face, "top-left") + 0.01


def _index_in_both_corners(face: np.ndarray) -> bool:
    return not (_index_at_bottom_right(face) or _index_at_bottom_right(cv2.rotate(face, cv2.ROTATE_180)))


def _turned(face: np.ndarray, quad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.rotate(face, cv2.ROTATE_180), np.roll(quad, 2, 0)


def upright(face: np.ndarray, quad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The face (and its quad) turned half round when its index sits at the bottom right. A face
    with an index in both corners is left as photographed; :func:`orient_deck` settles it."""
    return _turned(face, quad) if _index_at_bottom_right(face) else (face, quad)


# cards with a pip at the face's centre, which points the way the card is up (diamonds point both ways)
CENTRE_PIP_RANKS, CENTRE_PIP_SUITS = ("A", "3", "5", "9"), ("S", "H", "C")
PIP_SCALES = np.geomspace(1.2, 9.0, 14)  # the centre pip's size over the index's suit sign's (an ace's is large)
PIP_MARGIN = 0.05  # of normalised correlation: how much better one way up must match to count
# how far apart the index offsets (:func:`index_offset`) of the faces known upright and of those known
# turned must lie (face px) to tell every face's way up: the print off the card's centre by a quarter
# of that (bellot: 4.1 px apart; spider, warwick, nicu: under 0.5)
INDEX_SPLIT_PX = 2.0
MIN_PIP_FACES = 3  # faces whose centre pip told their way up, at least, before the others are turned by them
INDEX_ZONE = (0.3, 0.25)  # of the face's width and height, its top-left corner: where the index is


def pip_direction(face: np.ndarray, mask: np.ndarray) -> float:
    """How much better the pip at the face's centre matches the suit sign of its top-left index
    the right way up than turned round: above 0 where the face is upright, below where it is
    upside down, about 0 where the face has no such pip or no suit sign is found."""
    glyphs = find_index_glyphs(face, mask)
    if glyphs is None or glyphs[1] is None:
        return 0.0
    h, w = mask.shape
    x1, y1, x2, y2 = glyphs[1]
    gray = cv2.cvtColor(face, cv2.COLOR_BGR2GRAY).astype(np.float32)
    sign = gray[max(0, y1 - 1):y2 + 1, max(0, x1 - 1):x2 + 1]
    top, left = int(0.3 * h), int(0.25 * w)
    zone = gray[top:int(0.7 * h), left:int(0.75 * w)]
    best = [-1.0, -1.0]
    for scale in PIP_SCALES:
        pip = cv2.resize(sign, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
        if pip.shape[0] >= zone.shape[0] or pip.shape[1] >= zone.shape[1] or pip.std() < 1:
            continue
        ys, xs = np.mgrid[:zone.shape[0] - pip.shape[0] + 1, :zone.shape[1] - pip.shape[1] + 1]
        x, y = xs + left + pip.shape[1] / 2, ys + top + pip.shape[0] / 2  # each place's centre on the face
        centred = (np.abs(x - w / 2) < 0.12 * w) & (np.abs(y - h / 2) < 0.1 * h)
        if not centred.any():
            continue
        for k, template in enumerate((pip, cv2.rotate(pip, cv2.ROTATE_180))):
            best[k] = max(best[k], float(cv2.matchTemplate(zone, template, cv2.TM_CCOEFF_NORMED)[centred].max()))
    return best[0] - best[1]


def orient_deck(faces: dict[str, tuple[np.ndarray, str, np.ndarray]]) -> dict[str, tuple[np.ndarray, str, np.ndarray]]:
    """The deck's faces with an index in both corners each turned the way it was printed up. A
    print sits a little off the card's centre, so a face turned round has its index elsewhere
    (bellot: 2 px at 4 px/mm), and a court picture that is not double-headed shows its other half.
    The faces with a centre pip say which way is up (:func:`pip_direction`). Where their index
    offsets (:func:`index_offset`) tell upright from turned (INDEX_SPLIT_PX), every face is turned
    the way its own offset says; else only the faces with a centre pip are turned."""
    names = [n for n, (face, _, _) in faces.items() if _index_in_both_corners(face)]
    evened = even_light({n: faces[n][0] for n in names})
    mask = face_mask()
    pips = {n: pip_direction(evened[n], mask) for n in names if n[:-1] in CENTRE_PIP_RANKS and n[-1] in CENTRE_PIP_SUITS}
    offsets = {n: index_offset(evened[n]) for n in names}
    turn = {n: pip < -PIP_MARGIN for n, pip in pips.items()}
    split = _offset_split([offsets[n] for n, pip in pips.items() if pip >= PIP_MARGIN],
                          [offsets[n] for n, pip in pips.items() if pip <= -PIP_MARGIN])
    if split is not None:
        middle, apart = split
        turn = {n: (offsets[n] - middle) @ apart < 0 for n in names}
    out = dict(faces)
    for n in (n for n in names if turn.get(n)):
        face, photo, quad = faces[n]
        face, quad = _turned(face, quad)
        out[n] = (face, photo, quad)
    return out


def _offset_split(upright: list, turned: list) -> tuple[np.ndarray, np.ndarray] | None:
    """From the index offsets (:func:`index_offset`) of faces known upright and known turned: the
    point between the two ways up and the way from turned to upright, or None where the two ways up
    lie less than INDEX_SPLIT_PX apart or fewer than MIN_PIP_FACES faces are known. The rectification can shift every face a little
    whichever way it is up, so the point between is the two kinds' middle where there are both."""
    if len(upright) + len(turned) < MIN_PIP_FACES:
        return None
    up = np.median(upright, 0) if upright else None
    down = np.median(turned, 0) if turned else None
    middle = (up + down) / 2 if up is not None and down is not None else np.zeros(2)
    apart = 2 * (up - middle) if up is not None else 2 * (middle - down)
    return (middle, apart) if np.linalg.norm(apart) >= INDEX_SPLIT_PX else None


def index_offset(face: np.ndarray) -> np.ndarray:
    """Where the index in the face's top-left corner sits from the one in its bottom-right corner,
    that corner turned round (x, y face pixels, to a fraction of one): the same glyphs, so their
    phase correlation."""
    h, w = face.shape[:2]
    zh, zw = int(INDEX_ZONE[1] * h), int(INDEX_ZONE[0] * w)
    gray = cv2.cvtColor(face, cv2.COLOR_BGR2GRAY).astype(np.float32)
    window = cv2.createHanningWindow((zw, zh), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(cv2.rotate(gray, cv2.ROTATE_180)[:zh, :zw], gray[:zh, :zw], window)
    return np.array([dx, dy])


def _photo_cards(photo: Path) -> list[str]:
    """The cards a photo holds: its name, or the names in its .txt beside it."""
    listing = photo.with_suffix(".txt")
    names = listing.read_text().split() if listing.exists() else [photo.stem]
    try:
        return [str(parse_card(n)) for n in names]
    except CardError as exc:
        where = listing if listing.exists() else photo
        raise DeckError(f"{where}: {exc} (name a single-card photo by its card, e.g. AS.jpg or 10h.png)") from None


def extract_faces(photos: Path, progress: bool = True) -> dict[str, tuple[np.ndarray, str, np.ndarray]]:
    """Every card's rectified face from the photos in ``photos``: card -> (face, photo name, corners)."""
    files = sorted(p for p in Path(photos).iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    if not files:
        raise DeckError(f"{photos}: no photos (.jpg, .png, ...) in this folder")
    faces: dict[str, tuple[np.ndarray, str, np.ndarray]] = {}
    for k, photo in enumerate(files):
        names = _photo_cards(photo)
        image = cv2.imread(str(photo), cv2.IMREAD_COLOR)
        if image is None:
            raise DeckError(f"{photo}: not a readable image")
        quads = find_cards(image, len(names))
        if len(quads) < len(names):
            raise DeckError(f"{photo}: found {len(quads)} card outline(s), the photo should hold {len(names)} "
                            f"({' '.join(names)}); put the cards on a plain table, apart from each other, without glare on them")
        for name, quad in zip(names, quads):
            if name in faces:
                raise DeckError(f"{photo}: card {name} was already found in {faces[name][1]}")
            face, quad = upright(rectify(image, quad), quad)
            faces[name] = (face, photo.name, quad)
        if progress:
            print(f"\renrolling photos {k + 1}/{len(files)}: {len(faces)} cards", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    missing = [str(c) for c in full_deck() if str(c) not in faces]
    if missing:
        raise DeckError(f"{photos}: no photo of {', '.join(missing)} (52 cards are needed)")
    return orient_deck(faces)


def enrol_photos(photos: Path, out: Path, progress: bool = True) -> Path:
    faces = {name: (face, {"photo": photo, "corners_px": np.round(quad, 1).tolist()})
             for name, (face, photo, quad) in extract_faces(photos, progress).items()}
    return write_deck(faces, out, f"photos in {Path(photos).resolve()}")


# --- how close an enrolment came (tests, bench/bench_enrol.py) --------------------------------
def corner_error(quad: np.ndarray, truth: np.ndarray) -> float:
    """The largest distance (photo pixels) of a found card's corners from its true ones, the face
    read either way up (an index in both corners)."""
    return min(float(np.linalg.norm(quad - np.roll(truth, k, 0), axis=1).max()) for k in (0, 2))


def face_corner_errors(photos: Path, truth: dict[str, np.ndarray]) -> dict[str, float]:
    """By card, ``corner_error`` of the faces found in ``photos`` against their true corners."""
    return {name: corner_error(quad, truth[name]) for name, (_, _, quad) in extract_faces(photos, progress=False).items()}


def index_box_errors(enrolled: Path, measured: Path) -> dict[str, float]:
    """By card, the largest edge distance (face pixels) of the enrolled deck's index box from the
    one in the measured deck's index.json."""
    mine, theirs = (json.loads((Path(d) / "index.json").read_text())["index_boxes"] for d in (enrolled, measured))
    w, h = FACE_PX
    return {card: max(abs(a[0] - b[0]) * w, abs(a[2] - b[2]) * w, abs(a[1] - b[1]) * h, abs(a[3] - b[3]) * h)
            for card, a, b in ((card, mine[card], theirs[card]) for card in mine)}
