"""The paper's filters on a rack photo's detections, and its acceptance rule.

1. keep only boxes whose centre lies in one of the rack rows' y-bands (the visible corner
   indices); applied first, so a box outside the bands never outranks a good one below;
2. of boxes of different classes on one card corner, keep the most confident;
3. of two boxes of one class, keep the most confident;
then the read is accepted only with exactly 13 distinct cards, each in its own rack slot, and
(beyond the paper) each at least ``accept_confidence`` sure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.core.cards import DETECTOR_CLASSES
from .decode import Detections
from .metrics import box_iou

SAME_CORNER_IOU = 0.4


def in_bands(dets: Detections, bands: list[tuple[float, float]]) -> Detections:
    if not bands:
        return dets
    cy = (dets.boxes[:, 1] + dets.boxes[:, 3]) / 2
    keep = np.zeros(len(dets), bool)
    for lo, hi in bands:
        keep |= (cy >= lo) & (cy <= hi)
    return dets.take(np.flatnonzero(keep))


def _keep_best(dets: Detections, clash: np.ndarray) -> Detections:
    """Greedy by confidence: drop every box that clashes (``clash[i, j]``) with a more confident
    kept one."""
    order = np.argsort(-dets.scores, kind="stable")
    kept: list[int] = []
    for i in order:
        if not clash[i, kept].any():
            kept.append(i)
    return dets.take(np.array(kept, np.int64))


def one_per_corner(dets: Detections) -> Detections:
    centres = (dets.boxes[:, :2] + dets.boxes[:, 2:]) / 2
    size = np.minimum(dets.boxes[:, 2] - dets.boxes[:, 0], dets.boxes[:, 3] - dets.boxes[:, 1])
    close = np.linalg.norm(centres[:, None] - centres[None], axis=-1) < 0.5 * np.minimum(size[:, None], size[None])
    return _keep_best(dets, (box_iou(dets.boxes, dets.boxes) >= SAME_CORNER_IOU) | close)


def one_per_class(dets: Detections) -> Detections:
    return _keep_best(dets, dets.classes[:, None] == dets.classes[None])


@dataclass
class RackRead:
    dets: Detections
    slots: np.ndarray  # rack slot per detection
    ok: bool
    problem: str | None


def assign_slots(dets: Detections, slot_pixels: np.ndarray) -> np.ndarray:
    """Each box's rack slot: the slot whose visible index projects nearest the box centre."""
    if not len(dets):
        return np.zeros(0, np.int64)
    centres = (dets.boxes[:, :2] + dets.boxes[:, 2:]) / 2
    return np.linalg.norm(centres[:, None] - slot_pixels[None], axis=-1).argmin(1)


def read_rack(dets: Detections, bands: list[tuple[float, float]], slot_pixels: np.ndarray | None,
              accept_confidence: float = 0.0) -> RackRead:
    """Apply the filters and the acceptance rule; ``problem`` says what was wrong."""
    dets = one_per_class(one_per_corner(in_bands(dets, bands)))
    slots = assign_slots(dets, slot_pixels) if slot_pixels is not None else np.arange(len(dets))
    problem = None
    if len(dets) != 13:
        problem = f"read {len(dets)} cards, expected 13"
    elif slot_pixels is not None and len(set(slots.tolist())) != 13:
        counts = np.bincount(slots, minlength=13)
        shared = int(np.flatnonzero(counts > 1)[0])
        names = [DETECTOR_CLASSES[c] for c, s in zip(dets.classes, slots) if s == shared]
        problem = f"slot {shared} has {len(names)} cards ({', '.join(names)}); slot {int(np.flatnonzero(counts == 0)[0])} has none"
    elif len(dets) and dets.scores.min() < accept_confidence:
        weakest = int(np.argmin(dets.scores))
        problem = (f"{DETECTOR_CLASSES[dets.classes[weakest]]} in slot {int(slots[weakest])} read with confidence "
                   f"{dets.scores[weakest]:.2f} < {accept_confidence:.2f}")
    return RackRead(dets, slots, problem is None, problem)
