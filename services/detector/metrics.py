"""Detection metrics: mAP@0.5 and mAP@0.5:0.95 (COCO 101-point), precision and recall at a
confidence, per-class AP, and the most confused class pairs. A box of an index hidden in part
(generated scenes' ``partly-hidden``) counts neither way, as PASCAL VOC's "difficult" objects:
not needed, and a detection of its card there not a false one."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from services.core.cards import DETECTOR_CLASSES

IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix [len(a), len(b)] of x1 y1 x2 y2 boxes."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), np.float32)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(2)
    area_a = (a[:, 2:] - a[:, :2]).prod(1)
    area_b = (b[:, 2:] - b[:, :2]).prod(1)
    return inter / (area_a[:, None] + area_b[None] - inter + 1e-9)


def _average_precision(tp: np.ndarray, scores: np.ndarray, n_gt: int) -> float:
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = tp[order]
    ctp = np.cumsum(tp)
    recall = ctp / n_gt
    precision = ctp / np.arange(1, len(tp) + 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    points = np.linspace(0, 1, 101)
    idx = np.searchsorted(recall, points, side="left")
    return float(np.mean([precision[i] if i < len(precision) else 0.0 for i in idx]))


@dataclass
class Evaluator:
    """Accumulate (prediction, ground truth) per image, then ``summary()``."""

    nc: int = len(DETECTOR_CLASSES)
    confidence: float = 0.1
    _scores: list = field(default_factory=list)
    _classes: list = field(default_factory=list)
    _tp: list = field(default_factory=list)  # [n, 10] bool per IoU threshold
    _gt_counts: Counter = field(default_factory=Counter)
    _confusions: Counter = field(default_factory=Counter)
    _tp_at_conf: int = 0
    _pred_at_conf: int = 0

    def add(self, boxes, scores, classes, gt_boxes, gt_classes, hidden_boxes=(), hidden_classes=()) -> None:
        boxes, scores, classes = np.asarray(boxes).reshape(-1, 4), np.asarray(scores), np.asarray(classes)
        gt_boxes, gt_classes = np.asarray(gt_boxes).reshape(-1, 4), np.asarray(gt_classes)
        self._gt_counts.update(gt_classes.tolist())
        ious = box_iou(boxes, gt_boxes)
        tp = self._true_positives(ious, scores, classes, gt_classes)
        hidden = box_iou(boxes, np.asarray(hidden_boxes, np.float32).reshape(-1, 4)) >= 0.5
        kept = tp[:, 0] | ~(hidden & (classes[:, None] == np.asarray(hidden_classes)[None])).any(1)
        ious, scores, classes, tp = ious[kept], scores[kept], classes[kept], tp[kept]
        self._scores.append(scores)
        self._classes.append(classes)
        self._tp.append(tp)
        confident = scores >= self.confidence
        self._pred_at_conf += int(confident.sum())
        self._tp_at_conf += int(tp[confident, 0].sum())
        for i in np.flatnonzero(confident & ~tp[:, 0]):  # a wrong class on a real corner index
            if len(gt_boxes) and ious[i].max() >= 0.5:
                truth = int(gt_classes[ious[i].argmax()])
                if truth != classes[i]:
                    self._confusions[(truth, int(classes[i]))] += 1

    @staticmethod
    def _true_positives(ious, scores, classes, gt_classes) -> np.ndarray:
        """[len(scores), 10]: each box (``ious``: its IoU with each true box) a true positive at each
        IoU threshold (greedy by score)."""
        order = np.argsort(-scores, kind="stable")
        tp = np.zeros((len(scores), len(IOU_THRESHOLDS)), bool)
        for t, thr in enumerate(IOU_THRESHOLDS):
            taken = np.zeros(len(gt_classes), bool)
            for i in order:
                candidates = np.flatnonzero((gt_classes == classes[i]) & ~taken & (ious[i] >= thr))
                if len(candidates):
                    j = candidates[np.argmax(ious[i, candidates])]
                    taken[j] = True
                    tp[i, t] = True
        return tp

    def summary(self, worst: int = 10, pairs: int = 10) -> dict:
        scores = np.concatenate(self._scores) if self._scores else np.zeros(0)
        classes = np.concatenate(self._classes) if self._classes else np.zeros(0, np.int64)
        tp = np.concatenate(self._tp) if self._tp else np.zeros((0, len(IOU_THRESHOLDS)), bool)
        ap = np.full((self.nc, len(IOU_THRESHOLDS)), np.nan)
        for c in range(self.nc):
            sel = classes == c
            for t in range(len(IOU_THRESHOLDS)):
                ap[c, t] = _average_precision(tp[sel, t], scores[sel], self._gt_counts.get(c, 0))
        present = ~np.isnan(ap[:, 0])
        ap50 = ap[:, 0]
        n_gt = sum(self._gt_counts.values())
        order = [c for c in np.argsort(np.where(present, ap50, np.inf)) if present[c]][:worst]
        return {
            "images": len(self._scores),
            "boxes": n_gt,
            "map50": float(np.nanmean(ap50)) if present.any() else 0.0,
            "map50_95": float(np.nanmean(ap[present])) if present.any() else 0.0,
            "precision": self._tp_at_conf / self._pred_at_conf if self._pred_at_conf else 0.0,
            "recall": self._tp_at_conf / n_gt if n_gt else 0.0,
            "confidence": self.confidence,
            "worst_classes": [{"class": DETECTOR_CLASSES[c], "ap50": float(ap50[c])} for c in order],
            "confused_pairs": [{"truth": DETECTOR_CLASSES[a], "predicted": DETECTOR_CLASSES[b], "count": n}
                               for (a, b), n in self._confusions.most_common(pairs)],
        }
