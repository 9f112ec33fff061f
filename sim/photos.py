"""Labelled rack photos from the twin: random deals in random card styles placed in the rack,
photographed from the photo pose (nudged a little, as another look would be), with a box around
every visible upper corner index. For the detector's fine-tuning and for its read-rate figures."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from services.core.poses import pose_to_matrix
from services.core.cards import DETECTOR_CLASSES, full_deck
from services.core.cell import CARD_H, CARD_W, Geometry
from services.core.config import CellConfig
from .cardface import PX_PER_MM, STYLE_NAMES, render_face
from .twin import Twin

MODEL_SIZE = (640, 480)


def nudged_camera(geometry: Geometry, offset) -> np.ndarray:
    """The camera frame with the TCP at the photo pose shifted by ``offset`` (mm, deg)."""
    pose = np.array(geometry.config.photo_pose) + np.asarray(offset, float)
    return geometry.camera_frame(pose_to_matrix(pose))


def index_boxes(twin: Twin, cards, camera: np.ndarray, style: str, scale: float) -> list[tuple[int, list[float]]]:
    """(class, x1 y1 x2 y2) of every rack card's upper-left index, in photo pixels times ``scale``."""
    g = twin.geometry
    boxes = []
    for slot, card in enumerate(cards):
        _, (box, _) = render_face(card, style)
        x1, y1, x2, y2 = box
        corners = [(x, y) for x in (x1, x2) for y in (y1, y2)]
        T = g.slot_card(slot)
        points = [T[:3, :3] @ np.array([x / PX_PER_MM - CARD_W / 2, CARD_H / 2 - y / PX_PER_MM, 0.0]) + T[:3, 3]
                  for x, y in corners]
        pixels = g.project(np.array(points), twin.intrinsics, camera) * scale
        boxes.append((DETECTOR_CLASSES.index(str(card)), [*pixels.min(0), *pixels.max(0)]))
    return boxes


def rack_photo(twin: Twin, rng: np.random.Generator, styles=STYLE_NAMES):
    """Deal, fill the rack, take a nudged photo; returns (photo, cards by slot, boxes, style)."""
    style = str(rng.choice(styles))
    deck = full_deck()
    cards = [deck[int(i)] for i in rng.permutation(52)[:13]]
    twin.deal(cards, style=style)
    twin.fill_rack(cards)
    offset = [*rng.uniform(-8, 8, 3), *rng.uniform(-1.5, 1.5, 3)]
    camera = nudged_camera(twin.geometry, offset)
    return twin.render(camera), cards, index_boxes(twin, cards, camera, style, 1.0), style


def write_twin_dataset(out: Path, count: int, seed: int, config: CellConfig | None = None,
                       styles=STYLE_NAMES, progress: bool = True) -> Path:
    """``count`` labelled twin rack photos at the model's scale as a YOLO-format folder."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    config = config or CellConfig()
    twin = Twin(config)
    rng = np.random.default_rng(seed)
    w, h = MODEL_SIZE
    try:
        for i in range(count):
            photo, _, boxes, _ = rack_photo(twin, rng, styles)
            sx, sy = w / photo.shape[1], h / photo.shape[0]
            small = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA)
            name = f"rack_{i:05d}"
            cv2.imwrite(str(out / "images" / f"{name}.jpg"), small, [cv2.IMWRITE_JPEG_QUALITY, 95])
            lines = [f"{c} {(b[0] + b[2]) / 2 * sx / w:.6f} {(b[1] + b[3]) / 2 * sy / h:.6f} "
                     f"{(b[2] - b[0]) * sx / w:.6f} {(b[3] - b[1]) * sy / h:.6f}" for c, b in boxes]
            (out / "labels" / f"{name}.txt").write_text("\n".join(lines) + "\n")
            if progress and (i + 1) % max(1, count // 50) == 0:
                print(f"\rtwin rack photos {i + 1}/{count}", end="", file=sys.stderr, flush=True)
    finally:
        twin.close()
    if progress:
        print(file=sys.stderr)
    names = "\n".join(f"  {i}: {n}" for i, n in enumerate(DETECTOR_CLASSES))
    (out / "data.yaml").write_text(f"train: images\nval: images\nnc: 52\nnames:\n{names}\n")
    return out / "data.yaml"
