"""Frames from a folder of image files, in name order, over and over (replays)."""
from __future__ import annotations

import itertools
import threading
from pathlib import Path

import cv2
import numpy as np

from services.core.config import CameraConfig
from services.core.errors import ConfigError, NotReady

SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp"}


class FolderCamera:
    def __init__(self, config: CameraConfig):
        folder = Path(config.folder)
        files = sorted(p for p in folder.glob("*") if p.suffix.lower() in SUFFIXES) if folder.is_dir() else []
        if not files:
            raise ConfigError(f"camera.folder {config.folder!r}: no images there")
        self.files = files
        self._cycle = itertools.cycle(files)
        self._lock = threading.Lock()

    def capture(self) -> np.ndarray:
        with self._lock:
            path = next(self._cycle)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise NotReady(f"{path}: not a readable image")
        return image

    def close(self) -> None:
        pass
