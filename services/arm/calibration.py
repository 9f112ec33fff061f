"""The paper's camera-to-base transform: B = T C with C = [u, v, 1] pixel points and B = [x, y, 1]
base points; T = B C^-1 from three pairs, least squares beyond three, with the residual in mm.

``calibrate_on_twin`` places coloured marks at known points of the rack plane in the twin,
photographs them from the photo pose, finds them in the photo, and fits T."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.core.errors import BadRequest

# BGR colours of the marks, told apart in the photo by hue
MARK_COLOURS = ((0, 0, 255), (0, 255, 0), (255, 0, 0), (0, 255, 255), (255, 0, 255), (255, 255, 0))
MARK_SLOTS = (0, 5, 6, 12, 3, 9)


@dataclass(frozen=True)
class Calibration:
    T: np.ndarray  # 3x3
    residual_mm: float  # RMS over the points (0 for three points)
    max_residual_mm: float
    points: int

    def to_base(self, pixels) -> np.ndarray:
        pixels = np.asarray(pixels, float).reshape(-1, 2)
        return (np.c_[pixels, np.ones(len(pixels))] @ self.T.T)[:, :2]

    def toml(self) -> str:
        rows = ", ".join("[" + ", ".join(f"{v:.9g}" for v in row) + "]" for row in self.T)
        return (f"[calibration]\ncamera_to_base = [{rows}]\nresidual_mm = {self.residual_mm:.4f}\n"
                f"points = {self.points}\n")


def fit(pixels, base) -> Calibration:
    """T from point pairs; three give the exact inverse, more a least-squares fit."""
    C = np.c_[np.asarray(pixels, float).reshape(-1, 2), np.ones(len(pixels))]
    B = np.asarray(base, float).reshape(-1, 2)
    if len(C) < 3:
        raise BadRequest(f"the camera-to-base transform needs at least 3 point pairs, got {len(C)}")
    if np.linalg.matrix_rank(C) < 3:
        raise BadRequest("the calibration points are collinear: choose three that span the rack")
    if len(C) == 3:
        top = B.T @ np.linalg.inv(C.T)  # B = T C, columns are points
    else:
        top = np.linalg.lstsq(C, B, rcond=None)[0].T
    T = np.vstack([top, [0.0, 0.0, 1.0]])
    errors = np.linalg.norm((C @ T.T)[:, :2] - B, axis=1)
    return Calibration(T, float(np.sqrt(np.mean(errors ** 2))), float(errors.max()), len(C))


def find_marks(photo: np.ndarray) -> list[np.ndarray | None]:
    """Centroid of each coloured mark (None where a mark is not seen)."""
    found = []
    for colour in MARK_COLOURS:
        target = np.array(colour, np.int16)
        # the renderer shades colours: match on the colour's direction, not its exact value
        distance = np.abs(photo.astype(np.int16) * (255 / np.maximum(photo.max(2, keepdims=True), 1)) - target).max(2)
        mask = ((distance < 60) & (photo.max(2) > 60)).astype(np.uint8)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask)
        if n < 2:
            found.append(None)
            continue
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        found.append(centroids[biggest] if stats[biggest, cv2.CC_STAT_AREA] > 20 else None)
    return found


def calibrate_on_twin(config) -> tuple[Calibration, np.ndarray, np.ndarray]:
    """Marks at known rack points, one photo from the photo pose, the fit. Returns the
    calibration, the pixel points and the base points."""
    from sim.twin import Twin

    twin = Twin(config)
    try:
        g = twin.geometry
        points = []
        for slot, colour in zip(MARK_SLOTS, MARK_COLOURS):
            T = g.slot_card(slot).copy()
            T[:3, 3] += T[:3, 2] * 1.0  # just in front of the rack
            twin.add_mark(T, colour)
            points.append(T[:3, 3])
        photo = twin.render(g.camera_at_photo)
    finally:
        twin.close()
    found = find_marks(photo)
    pairs = [(p, b) for p, b in zip(found, points) if p is not None]
    if len(pairs) < 3:
        raise BadRequest(f"only {len(pairs)} calibration marks were found in the photo")
    pixels = np.array([p for p, _ in pairs])
    base = np.array([b[:2] for _, b in pairs])
    return fit(pixels, base), pixels, base


def write_calibration(path: Path, calibration: Calibration) -> Path:
    """Put the ``[calibration]`` table into a cell config file (replacing one already there)."""
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    text = re.sub(r"(?ms)^\[calibration\]\n.*?(?=^\[|\Z)", "", text).rstrip()
    path.write_text((text + "\n\n" if text else "") + calibration.toml())
    return path
