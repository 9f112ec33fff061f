"""The camera's device interface and the one place that picks its implementation by config."""
from __future__ import annotations

from typing import Protocol

import numpy as np

from services.core.config import CameraBackend as Kind, CellConfig


class CameraBackend(Protocol):
    def capture(self) -> np.ndarray:
        """One BGR frame; raises PokerError when no frame can be had. A backend whose frames are
        dear may also have ``preview()``: a cheaper frame for the stream."""

    def close(self) -> None:
        ...


def make_camera(config: CellConfig, session=None) -> CameraBackend:
    kind = config.camera.backend
    if kind is Kind.SIM:
        from .twin import TwinCamera

        return TwinCamera(session, config)
    if kind is Kind.TMVISION:
        from .tmvision import TmVisionCamera

        return TmVisionCamera(session, config)
    if kind is Kind.OPENCV:
        from .opencv import OpenCVCamera

        return OpenCVCamera(config.camera)
    from .files import FolderCamera

    return FolderCamera(config.camera)
