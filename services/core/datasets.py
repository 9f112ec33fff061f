"""YOLO-format dataset folders as this project writes them (``images/``, ``labels/``,
``data.yaml``, the class order of :data:`services.core.cards.DETECTOR_CLASSES`; for generated
scenes also ``partly-hidden/``, the indices hidden in part, which count neither way), and the contact
sheets of samples written beside them for a person to check."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .cards import DETECTOR_CLASSES

HIDDEN_FOLDER = "partly-hidden"  # beside labels/, in its format


def contact_sheet(images: list[np.ndarray], boxes: list[np.ndarray], titles: list[str], columns: int = 4,
                  width: int = 320) -> np.ndarray:
    """A grid of images with their boxes drawn and a title each."""
    tiles = []
    for img, bxs, title in zip(images, boxes, titles):
        s = width / img.shape[1]
        tile = cv2.resize(img, (width, int(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        for x1, y1, x2, y2 in bxs * s:
            cv2.rectangle(tile, (int(x1), int(y1)), (int(x2), int(y2)), (0, 255, 0), 1)
        cv2.putText(tile, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(tile, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    tile_h = max(t.shape[0] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, tile_h - t.shape[0] + 2, 0, 2, cv2.BORDER_CONSTANT) for t in tiles]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % columns)
    return np.concatenate([np.concatenate(tiles[r:r + columns], 1) for r in range(0, len(tiles), columns)], 0)


def write_labels(out: Path, name: str, image: np.ndarray, boxes: np.ndarray, classes: np.ndarray,
                 hidden: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """One image and its YOLO label file (class, centre and size as fractions of the image), and
    where given the (boxes, classes) of its partly hidden indices in HIDDEN_FOLDER (made already)."""
    cv2.imwrite(str(out / "images" / f"{name}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    _write_label_file(out / "labels" / f"{name}.txt", image.shape, boxes, classes)
    if hidden is not None:
        _write_label_file(out / HIDDEN_FOLDER / f"{name}.txt", image.shape, *hidden)


def _write_label_file(path: Path, shape: tuple, boxes: np.ndarray, classes: np.ndarray) -> None:
    h, w = shape[:2]
    lines = [f"{c} {(b[0] + b[2]) / 2 / w:.6f} {(b[1] + b[3]) / 2 / h:.6f} {(b[2] - b[0]) / w:.6f} {(b[3] - b[1]) / h:.6f}"
             for b, c in zip(boxes, classes)]
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def write_data_yaml(out: Path) -> Path:
    yaml = out / "data.yaml"
    names = "\n".join(f"  {i}: {n}" for i, n in enumerate(DETECTOR_CLASSES))
    yaml.write_text(f"train: images\nval: images\nnc: {len(DETECTOR_CLASSES)}\nnames:\n{names}\n")
    return yaml
