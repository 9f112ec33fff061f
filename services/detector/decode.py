"""Decoding YOLO ONNX outputs (YOLOv5, YOLOv8/YOLO11, end-to-end) and letterboxing.

Told apart by output shape: ``[1, N, 5 + nc]`` (v5: cx cy w h, objectness, class scores),
``[1, 4 + nc, N]`` (v8: cx cy w h, class scores), ``[1, K, 6]`` (end-to-end: x1 y1 x2 y2,
confidence, class).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np


class Layout(enum.Enum):
    YOLOV5 = "yolov5"
    YOLOV8 = "yolov8"
    END_TO_END = "end-to-end"


def detect_layout(shape: tuple[int, ...], nc: int) -> Layout:
    if len(shape) != 3 or shape[0] != 1:
        raise ValueError(f"model output of shape {shape} is not a YOLO head (expected [1, A, B])")
    _, a, b = shape
    if b == 6 and a != 4 + nc:
        return Layout.END_TO_END
    if a == 4 + nc and b != 5 + nc:
        return Layout.YOLOV8
    if b == 5 + nc:
        return Layout.YOLOV5
    raise ValueError(f"model output of shape {shape} fits no YOLO layout for {nc} classes "
                     f"(v5 [1, N, {5 + nc}], v8 [1, {4 + nc}, N], end-to-end [1, K, 6])")


@dataclass
class Detections:
    boxes: np.ndarray  # [N, 4] x1 y1 x2 y2, in the original image's pixels
    scores: np.ndarray  # [N]
    classes: np.ndarray  # [N] model class index

    def __len__(self) -> int:
        return len(self.scores)

    def take(self, keep) -> "Detections":
        return Detections(self.boxes[keep], self.scores[keep], self.classes[keep])


@dataclass(frozen=True)
class Letterbox:
    """Resize keeping the aspect ratio, pad centred with gray 114 (the Ultralytics letterbox)."""

    ratio: float
    pad_x: float
    pad_y: float

    @classmethod
    def fit(cls, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> "Letterbox":
        r = min(dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1])
        new_w, new_h = round(src_hw[1] * r), round(src_hw[0] * r)
        return cls(r, (dst_hw[1] - new_w) / 2, (dst_hw[0] - new_h) / 2)

    def apply(self, image: np.ndarray, dst_hw: tuple[int, int]) -> np.ndarray:
        h, w = image.shape[:2]
        new_w, new_h = round(w * self.ratio), round(h * self.ratio)
        if (new_w, new_h) != (w, h):
            image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA if self.ratio < 1 else cv2.INTER_LINEAR)
        top, left = int(round(self.pad_y - 0.1)), int(round(self.pad_x - 0.1))
        return cv2.copyMakeBorder(image, top, dst_hw[0] - new_h - top, left, dst_hw[1] - new_w - left,
                                  cv2.BORDER_CONSTANT, value=(114, 114, 114))

    def unmap(self, boxes: np.ndarray) -> np.ndarray:
        pad = np.array([self.pad_x, self.pad_y, self.pad_x, self.pad_y], np.float32)
        return (boxes - pad) / self.ratio


def to_blob(image_bgr: np.ndarray) -> np.ndarray:
    """BGR uint8 HWC to RGB float32 NCHW in [0, 1]."""
    return cv2.dnn.blobFromImage(image_bgr, 1 / 255.0, swapRB=True)


def _cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    return np.concatenate([b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2], 1)


def decode(output: np.ndarray, layout: Layout, confidence: float, top_k: int = 2000) -> Detections:
    """Raw head output to candidate detections above ``confidence`` (input pixels, pre-NMS)."""
    out = output[0]
    if layout is Layout.END_TO_END:
        keep = out[:, 4] >= confidence
        out = out[keep]
        return Detections(out[:, :4].astype(np.float32), out[:, 4].astype(np.float32), out[:, 5].astype(np.int64))
    if layout is Layout.YOLOV8:
        out = out.T
        boxes, cls_scores = out[:, :4], out[:, 4:]
    else:
        boxes, cls_scores = out[:, :4], out[:, 5:] * out[:, 4:5]
    classes = cls_scores.argmax(1)
    scores = cls_scores[np.arange(len(classes)), classes]
    keep = np.flatnonzero(scores >= confidence)
    if len(keep) > top_k:  # an untrained net passes every anchor: bound NMS's work
        keep = keep[np.argsort(-scores[keep])[:top_k]]
    return Detections(_cxcywh_to_xyxy(boxes[keep]).astype(np.float32), scores[keep].astype(np.float32),
                      classes[keep].astype(np.int64))


def nms(dets: Detections, iou: float, class_aware: bool = True) -> Detections:
    if not len(dets):
        return dets
    xywh = np.concatenate([dets.boxes[:, :2], dets.boxes[:, 2:] - dets.boxes[:, :2]], 1)
    if class_aware:
        keep = cv2.dnn.NMSBoxesBatched(xywh.tolist(), dets.scores.tolist(), dets.classes.tolist(), 0.0, iou)
    else:
        keep = cv2.dnn.NMSBoxes(xywh.tolist(), dets.scores.tolist(), 0.0, iou)
    keep = np.array(keep, np.int64).reshape(-1)
    return dets.take(keep[np.argsort(-dets.scores[keep])])
