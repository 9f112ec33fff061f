"""The annotated photo for the human double-check: boxes, labels, confidences, slots."""
from __future__ import annotations

import cv2
import numpy as np


def annotate(image: np.ndarray, cards: list[dict], problem: str | None) -> np.ndarray:
    out = image.copy()
    colour_ok, colour_bad = (40, 200, 40), (30, 30, 230)
    colour = colour_bad if problem else colour_ok
    for c in cards:
        x1, y1, x2, y2 = (int(round(v)) for v in c["box"])
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        label = f"{c['card']} {c['confidence']:.2f} s{c['slot']}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(out, (x1, y1 - th - 6), (x1 + tw + 4, y1), colour, -1)
        cv2.putText(out, label, (x1 + 2, y1 - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    banner = problem or f"{len(cards)} cards read"
    cv2.rectangle(out, (0, 0), (out.shape[1], 28), (0, 0, 0), -1)
    cv2.putText(out, banner, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 1, cv2.LINE_AA)
    return out
