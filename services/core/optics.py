"""Real light and optics for rendered images: what a camera over a card table does to a photo.

Applied to synthetic scenes and to the twin's photos, each kind seeded by the caller's RNG:

- ``light``: a light from one side (brightness falling off across the image), its intensity,
  its colour temperature (warm tungsten to cold daylight) and the camera's white-balance error;
- ``shadow``: a soft shadow (an arm, a hand, the rack's edge) across part of the image;
- ``glare``: a specular highlight on the glossy card surface, washing out what is under it;
- ``vignette``: the lens darkening the corners;
- ``defocus``: a disk blur (the cards a little outside the depth of field);
- ``motion``: a short line blur (the arm still settling when the photo is taken);
- ``noise``: sensor noise, shot noise growing with brightness plus read noise;
- ``jpeg``: the camera's compression at a random quality.

``realistic(rng, image)`` applies each with its probability, in the order a camera meets them.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

KINDS = ("light", "shadow", "glare", "vignette", "defocus", "motion", "noise", "jpeg")


def light(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    angle = rng.uniform(0, 2 * math.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = ((xx / w - 0.5) * math.cos(angle) + (yy / h - 0.5) * math.sin(angle))
    gain = rng.uniform(0.6, 1.3) * (1 + rng.uniform(0, 0.6) * ramp)
    kelvin = rng.uniform(-1, 1)  # -1 warm, +1 cold
    tint = np.array([1 + 0.18 * kelvin, 1.0, 1 - 0.18 * kelvin], np.float32)  # BGR
    balance = rng.uniform(0.9, 1.1, 3).astype(np.float32)
    out = img.astype(np.float32) * gain[..., None] * (tint * balance)[None, None]
    return np.clip(out + rng.uniform(-20, 20), 0, 255).astype(np.uint8)


def shadow(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    centre = rng.uniform([0, 0], [w, h])
    radius = rng.uniform(0.2, 0.6) * max(w, h)
    points = [centre + radius * rng.uniform(0.3, 1.0) * np.array([math.cos(a), math.sin(a)])
              for a in np.sort(rng.uniform(0, 2 * math.pi, 6))]
    mask = np.zeros((h, w), np.float32)
    cv2.fillPoly(mask, [np.array(points, np.int32)], 1.0)
    soft = int(rng.uniform(0.02, 0.08) * max(w, h)) * 2 + 1
    mask = cv2.GaussianBlur(mask, (soft, soft), 0)
    depth = rng.uniform(0.25, 0.6)
    return (img.astype(np.float32) * (1 - depth * mask)[..., None]).astype(np.uint8)


def glare(rng: np.random.Generator, img: np.ndarray, frame: tuple[float, float] | None = None) -> np.ndarray:
    """``frame``: where ``img`` is a crop of a photo, the photo's (w, h) in the crop's pixels; the
    highlight is then sized as on the photo and placed to cross the crop (often wider than it)."""
    h, w = img.shape[:2]
    at = rng.uniform(0, 1, 2)
    axes = _glare_axes(rng, frame or (w, h))
    reach = min(axes) // 2 if frame else 0  # the centre this near the crop: its inner disc crosses it
    centre = tuple(int(v) for v in -reach + at * (np.array([w, h]) + 2 * reach))
    return highlight(img, centre, axes, rng.uniform(0, 180), rng.uniform(0.4, 1.0))


def _glare_axes(rng: np.random.Generator, frame: tuple[float, float]) -> tuple[int, int]:
    return int(rng.uniform(0.03, 0.15) * frame[0]), int(rng.uniform(0.02, 0.08) * frame[1])


def glare_over(rng: np.random.Generator, img: np.ndarray, point) -> np.ndarray:
    """A highlight sized as :func:`glare` sizes them, at least 0.7 strong, centred on ``point`` (x, y pixels)."""
    axes = _glare_axes(rng, img.shape[1::-1])
    return highlight(img, tuple(int(v) for v in point), axes, rng.uniform(0, 180), rng.uniform(0.7, 1.0))


def highlight(img: np.ndarray, centre: tuple[int, int], axes: tuple[int, int], angle: float, strength: float) -> np.ndarray:
    """A lamp's specular highlight: an ellipse (``axes`` pixels, turned ``angle`` degrees) about
    ``centre``, soft at its edge, washing what is under it towards white by up to ``strength``."""
    mask = np.zeros(img.shape[:2], np.float32)
    cv2.ellipse(mask, centre, axes, angle, 0, 360, 1.0, -1)
    soft = max(3, int(axes[1]) | 1)
    mask = cv2.GaussianBlur(mask, (soft, soft), 0) * strength
    out = img.astype(np.float32) * (1 - mask[..., None]) + 255 * mask[..., None]
    return out.astype(np.uint8)


def vignette(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    falloff = 1 - rng.uniform(0.1, 0.4) * r2 / 2
    return (img.astype(np.float32) * falloff[..., None]).astype(np.uint8)


def defocus(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    radius = rng.uniform(0.8, 2.2)
    k = int(math.ceil(radius)) * 2 + 1
    kernel = np.zeros((k, k), np.float32)
    cv2.circle(kernel, (k // 2, k // 2), int(round(radius)), 1.0, -1)
    return cv2.filter2D(img, -1, kernel / kernel.sum())


def motion(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    length = int(rng.integers(3, 8))
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2] = 1.0
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), rng.uniform(0, 180), 1.0)
    kernel = cv2.warpAffine(kernel, rot, (length, length))
    return cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))


def noise(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    f = img.astype(np.float32)
    shot = np.sqrt(f) * np.float32(rng.uniform(0.2, 0.8))
    read = np.float32(rng.uniform(1, 6))
    out = f + rng.standard_normal(f.shape, dtype=np.float32) * (shot + read)
    return np.clip(out, 0, 255).astype(np.uint8)


def jpeg(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(45, 96))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


_STEPS = ((light, 0.9), (shadow, 0.3), (glare, 0.25), (vignette, 0.4), (defocus, 0.25), (motion, 0.15),
          (noise, 0.6), (jpeg, 0.6))


def realistic(rng: np.random.Generator, img: np.ndarray, strength: float = 1.0, skip: tuple[str, ...] = (),
              highlights_at=()) -> np.ndarray:
    """``img`` as a camera at a card table would take it; ``strength`` scales each kind's chance,
    ``skip`` leaves kinds out (a phone held still over a card: no motion blur); each of
    ``highlights_at`` (x, y pixels) gets a highlight as well (:func:`glare_over`), where the glare is laid."""
    for step, chance in _STEPS:
        if step is glare:
            for point in highlights_at:
                img = glare_over(rng, img, point)
        if rng.random() < chance * strength and step.__name__ not in skip:
            img = step(rng, img)
    return img
