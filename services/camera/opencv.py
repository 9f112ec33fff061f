"""Frames from OpenCV capture: a device index, a video file or a stream URL."""
from __future__ import annotations

import threading

import cv2
import numpy as np

from services.core.config import CameraConfig
from services.core.errors import NotReady


class OpenCVCamera:
    def __init__(self, config: CameraConfig):
        source = int(config.device) if config.device.isdigit() else config.device
        self.source = source
        self._lock = threading.Lock()
        self.capture_device = cv2.VideoCapture(source)
        if not self.capture_device.isOpened():
            raise NotReady(f"camera.device {config.device!r}: OpenCV cannot open it")
        self.capture_device.set(cv2.CAP_PROP_FRAME_WIDTH, config.intrinsics.width)
        self.capture_device.set(cv2.CAP_PROP_FRAME_HEIGHT, config.intrinsics.height)

    def capture(self) -> np.ndarray:
        with self._lock:
            ok, frame = self.capture_device.read()
        if not ok or frame is None:
            raise NotReady(f"camera {self.source!r} gave no frame")
        return frame

    def close(self) -> None:
        self.capture_device.release()
