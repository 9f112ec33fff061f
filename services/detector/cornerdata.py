"""Training data of the corner classifier: each rack card's corner crop from twin rack photos of
given decks (cards sitting as real ones do, the photo pose nudged, random light and optics), cut
exactly as the service cuts it (the nominal slot's crop moved by the photo's offset, here the card's
own index offset plus an error as large as the registration's), with its card.

Written in parts of ``PART_PHOTOS`` photos (``part-0000.npz`` ...: ``crops`` uint8 [N, h, w, 3],
``classes`` in DETECTOR_CLASSES order, ``decks`` names, ``view`` the crops' view's name), so a stopped run keeps what it wrote and
goes on after it; ``samples.png`` shows the first crops with their cards.
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from services.core import optics
from services.core.cards import DETECTOR_CLASSES
from services.core.cell import CARD_W, CARD_H, INDEX_CENTRE
from services.core.config import CellConfig
from services.core.decks import Deck, Face
from services.core.errors import ConfigError
from .boxes import box_crop
from .corners import BOX_VIEW, INDEX_VIEW, VIEWS, RackCorners, View

PART_PHOTOS = 50
PART_SCENES = 500
# a detector's box off the truth: its centre by up to this share of the box's side, each side
# scaled by up to this log-factor (both normal, one sigma)
BOX_SHIFT, BOX_SCALE = 0.06, 0.08
REGISTRATION_ERROR_PX = 6.0  # a photo's crop placed up to this far off (camera pixels; about 2.75 mm)
REGISTRATION_ERROR_MM = 2.75
FACE_OVERSAMPLE = 2  # face crops are drawn at twice the crop's scale, then area-averaged down


def fine_px_per_mm(view: View) -> float:
    return FACE_OVERSAMPLE * view.px_per_mm


def photo_crops(shot, views: list[RackCorners], slot_pixels: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Each view's [13, h, w, 3] crops of a :class:`sim.photos.RackPhoto`, slot by slot, every view
    placed as the service places them: one offset a slot for all views."""
    crops = [[] for _ in views]
    for slot, (_, box) in enumerate(shot.boxes):
        centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
        offset = centre - slot_pixels[slot] + rng.uniform(-REGISTRATION_ERROR_PX, REGISTRATION_ERROR_PX, 2)
        for view_crops, corners in zip(crops, views):
            view_crops.append(corners.crop(shot.photo, slot, offset))
    return [np.stack(c) for c in crops]


def face_crop(face: Face, rng: np.random.Generator, view: View = INDEX_VIEW) -> np.ndarray:
    """A crop of ``view`` made straight from a face image, as the rack photo would show it
    (:func:`view_corner` of the face resampled at the crop's scale), placed as the service places
    it: the view moved by the offset of the face's top-left index from the nominal one."""
    mm = fine_px_per_mm(view)
    image, alpha = _face_at(face, mm)
    x1, y1, x2, y2 = np.array(face.boxes[0]) * mm * CARD_W / face.size[0]
    nominal = np.array([INDEX_CENTRE[0] + CARD_W / 2, CARD_H / 2 - INDEX_CENTRE[1]]) * mm
    at = np.array([view.centre_mm[0] + CARD_W / 2, CARD_H / 2 - view.centre_mm[1]]) * mm
    return view_corner(image, alpha, at + np.array([(x1 + x2) / 2, (y1 + y2) / 2]) - nominal, rng, view)


def view_corner(image: np.ndarray, alpha: np.ndarray, centre: np.ndarray, rng: np.random.Generator,
                view: View = INDEX_VIEW) -> np.ndarray:
    """The crop of ``view`` of a card ``image`` (with its ``alpha``, at :func:`fine_px_per_mm`)
    around ``centre`` (pixels) as the rack photo would show it: placed up to the registration
    error off, turned and scaled a little, seen a little askew, on the rack's dark back,
    resampled at the photo's scale, lit and noised."""
    w, h = view.size_px
    fine = FACE_OVERSAMPLE * np.array([w, h])
    centre = centre + rng.uniform(-1, 1, 2) * REGISTRATION_ERROR_MM * fine_px_per_mm(view)
    half = fine / 2 * rng.uniform(0.93, 1.07)
    a = np.radians(rng.uniform(-2.5, 2.5))
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    src = centre + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half) @ rot.T
    dst = np.array([[0, 0], [fine[0], 0], fine, [0, fine[1]]]) + rng.normal(0, 0.015, (4, 2)) * fine
    matrix = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    size = tuple(int(v) for v in fine)
    card = cv2.warpPerspective(image, matrix, size, flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(alpha, matrix, size, flags=cv2.INTER_LINEAR)[..., None] / 255.0
    back = np.full((*size[::-1], 3), rng.uniform(15, 90), np.float32) * rng.uniform(0.85, 1.15, 3)
    crop = cv2.resize((card * mask + back * (1 - mask)).astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        crop = cv2.GaussianBlur(crop, (0, 0), rng.uniform(0.4, 0.9))
    return optics.realistic(rng, crop, skip=("vignette", "glare", "shadow"))


def _face_at(face: Face, px_per_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """``face`` resampled to ``px_per_mm`` (area-averaged, as a camera sees it), kept for the next crop."""
    key = (id(face), px_per_mm)
    if key not in _RESAMPLED:
        size = (int(round(CARD_W * px_per_mm)), int(round(CARD_H * px_per_mm)))
        _RESAMPLED[key] = (face, cv2.resize(face.image, size, interpolation=cv2.INTER_AREA),
                           cv2.resize(face.alpha, size, interpolation=cv2.INTER_AREA))
    return _RESAMPLED[key][1:]


_RESAMPLED: dict = {}  # (id of a face, scale) -> (the face, kept alive so its id stays its own; image; alpha)


def write_face_crops(out: str | Path, count: int, seed: int, decks: tuple[Deck, ...], progress: bool = True,
                     view: View = INDEX_VIEW) -> Path:
    """``count`` crops of ``view`` made straight from the faces of ``decks`` (:func:`face_crop`),
    in the parts layout of the twin's crops."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    crops, classes, names = [], [], []
    for k in range(count):
        deck = decks[int(rng.integers(len(decks)))]
        card = list(deck.faces)[int(rng.integers(len(deck.faces)))]
        crops.append(face_crop(deck.faces[card], rng, view))
        classes.append(DETECTOR_CLASSES.index(str(card)))
        names.append(deck.name)
        if progress and (k + 1) % 500 == 0:
            print(f"\rface crops {k + 1}/{count}", end="", file=sys.stderr, flush=True)
    _write_part(out, 0, crops, classes, names, view)
    if progress:
        print(file=sys.stderr)
    return out


def _write_part(out: Path, part: int, crops: list, classes: list, names: list, view: View = INDEX_VIEW) -> None:
    tmp = out / f"part-{part:04d}.tmp.npz"
    np.savez_compressed(tmp, crops=np.stack(crops) if crops[0].ndim == 3 else np.concatenate(crops),
                        classes=np.array(classes, np.int16), decks=np.array(names), view=np.array(view.name))
    tmp.replace(out / f"part-{part:04d}.npz")  # a part is there whole or not at all
    if part == 0:
        first = np.stack(crops[:64]) if crops[0].ndim == 3 else np.concatenate(crops)[:64]
        cv2.imwrite(str(out / "samples.png"), crop_sheet(first, classes[:64]))


def _parts(out: Path) -> list[Path]:
    """The whole parts in ``out`` (not one being written, or left half-written by a stopped run)."""
    return sorted(p for p in out.glob("part-*.npz") if not p.name.endswith(".tmp.npz"))


def write_corner_crops(outs: dict[View, Path], photos: int, seed: int, decks: tuple[Deck, ...],
                       config: CellConfig | None = None, progress: bool = True) -> dict[View, Path]:
    """``photos`` twin rack photos' crops (13 each) of each view into its folder of ``outs``: each
    photo rendered once for all views; parts already there in every folder are kept."""
    from services.core.cell import Geometry
    from sim.photos import rack_photo
    from sim.twin import Twin

    outs = {view: Path(out) for view, out in outs.items()}
    for out in outs.values():
        out.mkdir(parents=True, exist_ok=True)
    config = config or CellConfig()
    geometry, intrinsics = Geometry(config.cell), config.camera.intrinsics
    views, slot_pixels = [RackCorners(geometry, intrinsics, v) for v in outs], geometry.slot_index_pixels(intrinsics)
    twin = Twin(config)
    try:
        for part in range(min(len(_parts(out)) for out in outs.values()), -(-photos // PART_PHOTOS)):
            rng = np.random.default_rng([seed, part])
            crops, classes, names = [[] for _ in views], [], []
            for k in range(min(PART_PHOTOS, photos - part * PART_PHOTOS)):
                shot = rack_photo(twin, rng, decks)
                for view_crops, c in zip(crops, photo_crops(shot, views, slot_pixels, rng)):
                    view_crops.append(c)
                classes += [c for c, _ in shot.boxes]
                names += [shot.deck.name] * 13
                if progress:
                    print(f"\rcorner crops: photo {part * PART_PHOTOS + k + 1}/{photos}", end="", file=sys.stderr, flush=True)
            for (view, out), view_crops in zip(outs.items(), crops):
                _write_part(out, part, view_crops, classes, names, view)
    finally:
        twin.close()
    if progress:
        print(file=sys.stderr)
    return outs


def jittered(box: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``box`` (x1 y1 x2 y2) moved and resized as a detector's box of that index may be."""
    centre, size = (box[:2] + box[2:]) / 2, box[2:] - box[:2]
    centre = centre + rng.normal(0, BOX_SHIFT, 2) * size.max()
    size = size * np.exp(rng.normal(0, BOX_SCALE, 2))
    return np.concatenate([centre - size / 2, centre + size / 2])


def write_box_crops(out: str | Path, scenes: int, seed: int, decks: tuple[Deck, ...], progress: bool = True) -> Path:
    """The box view's crop of every visible index box of ``scenes`` synthetic scenes of ``decks``
    (:func:`services.detector.synthetic.make_scene`), each box jittered as a detector's box is;
    in parts of PART_SCENES scenes, those already there kept."""
    from .synthetic import make_scene

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for part in range(len(_parts(out)), -(-scenes // PART_SCENES)):
        rng = np.random.default_rng([seed, part])
        crops, classes, names = [], [], []
        for k in range(min(PART_SCENES, scenes - part * PART_SCENES)):
            deck = decks[int(rng.integers(len(decks)))]
            scene = make_scene(rng, deck)
            crops += [box_crop(scene.image, jittered(box, rng)) for box in scene.boxes]
            classes += scene.classes.tolist()
            names += [deck.name] * len(scene.boxes)
            if progress:
                print(f"\rbox crops: scene {part * PART_SCENES + k + 1}/{scenes}", end="", file=sys.stderr, flush=True)
        _write_part(out, part, crops, classes, names, BOX_VIEW)
    if progress:
        print(file=sys.stderr)
    return out


def load_corner_crops(folders) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(crops, classes, deck names) of every part in ``folders``, all of one view."""
    crops_view(folders)
    parts = [np.load(p) for folder in folders for p in _parts(Path(folder))]
    return tuple(np.concatenate([p[k] for p in parts]) for k in ("crops", "classes", "decks"))


def crops_view(folders) -> View:
    """The one view the crops of ``folders`` show (parts written before views were named: the index)."""
    paths = [p for folder in folders for p in _parts(Path(folder))]
    if not paths:
        raise FileNotFoundError(f"no corner crops (part-*.npz) in {', '.join(map(str, folders))}")
    names = {}
    for path in paths:
        with np.load(path) as part:
            names.setdefault(str(part["view"]) if "view" in part.files else INDEX_VIEW.name, path)
    if len(names) > 1:
        raise ConfigError("corner crops of several views: " + ", ".join(f"{v} ({p})" for v, p in names.items()))
    name = next(iter(names))
    if name not in VIEWS:
        raise ConfigError(f"{names[name]}: crops of an unknown view {name!r} (known: {', '.join(VIEWS)})")
    return VIEWS[name]


def crop_sheet(crops: np.ndarray, classes, reads=None, columns: int = 16) -> np.ndarray:
    """The crops in a grid, each with its card (and the classifier's read, red where it differs)."""
    h, w = crops.shape[1:3]
    scale = 2
    rows = -(-len(crops) // columns)
    sheet = np.full((rows * (h * scale + 16), columns * w * scale, 3), 255, np.uint8)
    for k, crop in enumerate(crops):
        y, x = (k // columns) * (h * scale + 16), (k % columns) * w * scale
        sheet[y:y + h * scale, x:x + w * scale] = cv2.resize(crop, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
        text = DETECTOR_CLASSES[classes[k]]
        colour = (0, 0, 0)
        if reads is not None and reads[k] != classes[k]:
            text, colour = f"{text}>{DETECTOR_CLASSES[reads[k]]}", (0, 0, 220)
        cv2.putText(sheet, text, (x + 2, y + h * scale + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)
    return sheet
