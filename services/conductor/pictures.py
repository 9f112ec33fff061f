"""The picture of the three hands for the human double-check: card faces laid out as front,
middle and back, each row with its category, and the expected points."""
from __future__ import annotations

import cv2
import numpy as np

from services.core.cards import parse_card
from services.core.cardface import render_face

CARD_W, CARD_H = 126, 176


def hands_picture(arrangement: dict, title: str = "") -> np.ndarray:
    gap, label_w, top = 10, 230, 50
    width = label_w + 5 * (CARD_W + gap) + gap
    height = top + 3 * (CARD_H + gap) + 40
    img = np.full((height, width, 3), (40, 90, 50), np.uint8)
    cv2.putText(img, title or "the robot's hands", (gap, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    for r, row in enumerate(("front", "middle", "back")):
        y = top + r * (CARD_H + gap)
        cv2.putText(img, row, (gap, y + 60), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (255, 255, 255), 2, cv2.LINE_AA)
        category = arrangement.get("categories", {}).get(row, "")
        cv2.putText(img, category, (gap, y + 95), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (200, 230, 200), 1, cv2.LINE_AA)
        for i, text in enumerate(arrangement[row]):
            face, _ = render_face(parse_card(text))
            face = cv2.resize(face, (CARD_W, CARD_H), interpolation=cv2.INTER_AREA)
            x = label_w + gap + i * (CARD_W + gap)
            mask = face.sum(2) > 0
            img[y:y + CARD_H, x:x + CARD_W][mask] = face[mask]
    points = arrangement.get("expected_points")
    if points is not None:
        cv2.putText(img, f"expected points against three opponents: {points:+.2f} ({arrangement.get('strategy', '')})",
                    (gap, height - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img
