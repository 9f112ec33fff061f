"""YOLO-format dataset folders: a ``data.yaml`` with ``names`` and an image folder, or a folder
with ``images/`` and ``labels/`` (one ``class cx cy w h`` line per box, normalised).

Class names are mapped to the project's cards by name (any case, ``10`` or ``T``), so a
dataset whose class order differs from the model's reads correctly. A missing label file is an
image with no boxes. Generated scenes also give their partly hidden indices (``partly-hidden/``,
the same format), which the figures count neither way.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from services.core.cards import DETECTOR_CLASSES, card_from_class_name, class_index
from services.core.datasets import HIDDEN_FOLDER
from services.core.errors import BadRequest, CardError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp"}


class DatasetError(BadRequest):
    code = "bad_dataset"


@dataclass(frozen=True)
class Item:
    image: Path
    boxes: np.ndarray  # [N, 4] x1 y1 x2 y2 pixels
    classes: np.ndarray  # [N] project class index (DETECTOR_CLASSES order)
    # the indices hidden in part (generated scenes): found or not, they count neither way
    hidden_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    hidden_classes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _parse_names(yaml_path: Path) -> list[str]:
    """The ``names`` of a data.yaml: a list (``[a, b]`` or ``- a`` lines) or an ``i: name`` map."""
    text = yaml_path.read_text()
    match = re.search(r"^names:[ \t]*(.*)$", text, re.M)
    if not match:
        raise DatasetError(f"{yaml_path}: no 'names' key")
    inline = match.group(1).strip()
    if inline.startswith("["):
        return [n.strip().strip("'\"") for n in inline.strip("[]").split(",") if n.strip()]
    names: dict[int, str] = {}
    for line in text[match.end():].splitlines():
        if line and not line[0].isspace() and not line.startswith("-"):
            break
        item = line.strip()
        if not item:
            continue
        if item.startswith("-"):
            names[len(names)] = item[1:].strip().strip("'\"")
        elif ":" in item:
            key, value = item.split(":", 1)
            names[int(key)] = value.strip().strip("'\"")
    return [names[i] for i in range(len(names))]


def _yaml_value(text: str, key: str) -> str | None:
    match = re.search(rf"^{key}:[ \t]*(.+)$", text, re.M)
    return match.group(1).strip().strip("'\"") if match else None


def class_map(names: list[str], where: Path) -> np.ndarray:
    """Dataset class index -> project class index, refusing names that are not cards."""
    mapping = []
    for i, name in enumerate(names):
        try:
            mapping.append(class_index(card_from_class_name(name)))
        except CardError as exc:
            raise DatasetError(f"{where}: class {i} {name!r} is not a card ({exc})") from None
    return np.array(mapping, np.int64)


def _image_dirs(root: Path) -> tuple[list[Path], list[str]]:
    """The image folders of a dataset and its class names (canonical order when none given)."""
    yaml = root if root.suffix in (".yaml", ".yml") else root / "data.yaml"
    if yaml.exists():
        text = yaml.read_text()
        names = _parse_names(yaml)
        base = Path(_yaml_value(text, "path") or yaml.parent)
        if not base.is_absolute():
            base = yaml.parent / base
        folders = []
        for split in ("val", "test", "train"):
            value = _yaml_value(text, split)
            if value and (base / value).is_dir() and (base / value) not in folders:
                folders.append(base / value)
        if not folders and (yaml.parent / "images").is_dir():
            folders.append(yaml.parent / "images")
        if not folders:
            raise DatasetError(f"{yaml}: no image folder found (looked for val/test/train and images/)")
        return folders, names
    if (root / "images").is_dir():
        return [root / "images"], list(DETECTOR_CLASSES)
    raise DatasetError(f"{root}: not a YOLO dataset (no data.yaml, no images/ folder)")


def _label_path(image: Path, folder: str = "labels") -> Path:
    parts = list(image.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "images":
            parts[i] = folder
            return Path(*parts).with_suffix(".txt")
    return image.with_suffix(".txt") if folder == "labels" else image.parent / folder / f"{image.stem}.txt"


def read_labels(path: Path, width: int, height: int, mapping: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if not path.exists():
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    boxes, classes = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            cls, cx, cy, w, h = int(fields[0]), *map(float, fields[1:5])
            if len(fields) != 5:
                raise ValueError
        except (ValueError, IndexError):
            raise DatasetError(f"{path}:{lineno}: expected 'class cx cy w h', got {line.strip()!r}") from None
        if not 0 <= cls < len(mapping):
            raise DatasetError(f"{path}:{lineno}: class {cls} is not in the dataset's {len(mapping)} names")
        x1, y1, x2, y2 = cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2
        eps = 1e-3
        if w <= 0 or h <= 0 or x1 < -eps or y1 < -eps or x2 > 1 + eps or y2 > 1 + eps:
            raise DatasetError(f"{path}:{lineno}: box {cx:g} {cy:g} {w:g} {h:g} lies outside the image")
        boxes.append([x1 * width, y1 * height, x2 * width, y2 * height])
        classes.append(mapping[cls])
    return np.array(boxes, np.float32).reshape(-1, 4), np.array(classes, np.int64)


def load_dataset(root: str | Path) -> list[Item]:
    """Every image of a YOLO-format dataset with its boxes (and partly hidden ones) in project class indices."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset")
    folders, names = _image_dirs(root)
    mapping = class_map(names, root)
    items = []
    for folder in folders:
        for image in sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
            size = _image_size(image)
            boxes, classes = read_labels(_label_path(image), size[0], size[1], mapping)
            hidden = read_labels(_label_path(image, HIDDEN_FOLDER), size[0], size[1], mapping)
            items.append(Item(image, boxes, classes, *hidden))
    if not items:
        raise DatasetError(f"{root}: no images found")
    return items


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: not a readable image")
    return img.shape[1], img.shape[0]
