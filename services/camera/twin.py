"""Frames from the twin: asks ``{prefix}/sim/@cmd/render`` at the arm's eye-in-hand pose."""
from __future__ import annotations

import numpy as np

from services.core.config import CellConfig
from services.core.errors import NotReady
from services.core.images import decode_image
from services.core.zservice import Binary, Client


class TwinCamera:
    def __init__(self, session, config: CellConfig):
        self.client = Client(session, config.prefix)
        self.max_pixels = 4 * config.camera.intrinsics.width * config.camera.intrinsics.height

    def capture(self) -> np.ndarray:
        reply = self.client.call("sim", "render", {}, timeout=10.0)
        if not isinstance(reply, Binary):
            raise NotReady(f"the twin answered a render with {type(reply).__name__}, not an image")
        return decode_image(reply.data, self.max_pixels)

    def close(self) -> None:
        pass

