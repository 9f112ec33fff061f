"""The detector's second stage: each index box the detector found, read again by a small
classifier of the box's own crop (``cards-boxes.onnx``, a corner classifier of the ``box`` view).

On decks it never saw, the detector finds the indices (class-agnostic AP@0.5 0.93-0.99 on the
held-out decks' scenes) but names their cards far worse (mAP@0.5 0.69-0.90): it has learnt glyphs,
not what a rank or a suit is. A classifier trained on index crops alone, with the detector's box
errors in them, names them far better. ``TwoStage`` puts the two together behind the detector's own
``detect``: boxes merged across cards, each box's crop read, and each box given its most probable
cards (the classifier's, weighed by the detector's own), scored by the detector's confidence that
the box is an index times the card's probability.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.core.errors import ConfigError
from .corners import BOX_VIEW, CornerClassifier
from .decode import Detections, nms
from .metrics import box_iou

BOX_CONTEXT = 1.25  # the crop's side: the box's longer side times this (the glyphs with a margin)
CARDS_PER_BOX = 3  # each box answers with its likeliest cards (the same scenes: 0.944 with one, 0.959 with two, 0.962)
# The detector's word on a box's card counts, never alone: its score for the card plus this
# multiplies the classifier's probability (300 calibration scenes of the held-out decks, seeds
# apart from the bench's: mAP@0.5 0.954 with the classifier alone, 0.962 with 0.1 or 0.3, 0.959
# with 1; bellot, the worst, 0.876 / 0.920 / 0.911 / 0.896)
DETECTOR_FLOOR = 0.3
BOX_ZOOM = 1.15  # its training scales each crop by up to this much either way (the detector's boxes vary more)
SHIPPED_BOXES = Path(__file__).with_name("weights") / "cards-boxes.onnx"


def box_crop(image: np.ndarray, box, size_px: int = BOX_VIEW.size_px[0]) -> np.ndarray:
    """The square crop (``size_px``, BGR) centred on ``box`` (x1 y1 x2 y2 pixels of ``image``),
    BOX_CONTEXT times its longer side; the image's edge repeated where the square leaves it."""
    x1, y1, x2, y2 = (float(v) for v in box)
    side = BOX_CONTEXT * max(x2 - x1, y2 - y1, 1.0)
    scale = size_px / side
    matrix = np.float32([[scale, 0, size_px / 2 - scale * (x1 + x2) / 2],
                         [0, scale, size_px / 2 - scale * (y1 + y2) / 2]])
    return cv2.warpAffine(image, matrix, (size_px, size_px), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class BoxClassifier:
    """A corner classifier of the ``box`` view: [N, 3, 48, 48] crops in, [N, 52] cards out."""

    def __init__(self, path: str | Path = SHIPPED_BOXES, runtime: str = "onnxruntime"):
        self.classifier = CornerClassifier(SHIPPED_BOXES if str(path) == SHIPPED_BOXES.stem else path, runtime)
        self.path = self.classifier.path
        if [v.name for v in self.classifier.views] != [BOX_VIEW.name]:
            raise ConfigError(f"{self.path}: not a classifier of detector boxes (its views: "
                              f"{', '.join(v.name for v in self.classifier.views)}; expected {BOX_VIEW.name})")

    def probabilities(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """[len(boxes), 52] card probabilities of each box's crop."""
        if not len(boxes):
            return np.zeros((0, 52), np.float32)
        return self.classifier.probabilities(np.stack([box_crop(image, b) for b in boxes]))


def detector_cards(found: Detections, dets: Detections) -> np.ndarray:
    """[len(found), 52]: per box of ``found``, each card's best score among the detector's boxes
    ``dets`` that overlap it (IoU above 0.5); 0 for a card it did not propose there."""
    scores = np.zeros((len(found), 52), np.float32)
    overlaps = box_iou(found.boxes, dets.boxes) > 0.5
    for i, j in zip(*np.nonzero(overlaps)):
        scores[i, dets.classes[j]] = max(scores[i, dets.classes[j]], dets.scores[j])
    return scores


def box_scores(proposed: np.ndarray) -> np.ndarray:
    """How sure the detector is that each box is an index at all: any of its cards there right,
    each score taken as a chance of its own (1 - the product of 1 - each). A detector unsure which
    of several cards a box shows is still sure there is one (calibration scenes as above: mAP@0.5
    0.962 with the box's best score, 0.967 with this)."""
    return 1 - np.prod(1 - proposed, 1)


class TwoStage:
    """A detector and a box classifier, answering ``detect`` as a detector does: each box's cards
    are the classifier's probabilities times (the detector's score for the card + DETECTOR_FLOOR),
    each scored by that times :func:`box_scores`."""

    def __init__(self, detector, boxes: BoxClassifier, cards_per_box: int = CARDS_PER_BOX):
        self.detector, self.boxes, self.cards_per_box = detector, boxes, cards_per_box

    def detect(self, image: np.ndarray, confidence: float = 0.1, iou: float = 0.45) -> Detections:
        dets = self.detector.detect(image, confidence, iou)
        found = nms(dets, iou, class_aware=False)
        proposed = detector_cards(found, dets)
        probs = self.boxes.probabilities(image, found.boxes) * (proposed + DETECTOR_FLOOR)
        probs /= np.maximum(probs.sum(1, keepdims=True), 1e-12)
        best = np.argsort(-probs, 1)[:, :self.cards_per_box]
        scores = (box_scores(proposed)[:, None] * np.take_along_axis(probs, best, 1)).ravel()
        keep = scores >= confidence
        return Detections(np.repeat(found.boxes, best.shape[1], 0)[keep], scores[keep].astype(np.float32),
                          best.ravel()[keep].astype(np.int64))
