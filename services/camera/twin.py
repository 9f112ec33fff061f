"""Frames from the twin: asks ``{prefix}/sim/@cmd/render`` at the arm's eye-in-hand pose."""
from __future__ import annotations

import numpy as np

from services.core.config import CellConfig
from services.core.errors import NotReady
from services.core.images import decode_image
from services.core.zservice import Binary, Client


PREVIEW_SIZE = 0.25


class TwinCamera:
    def __init__(self, session, config: CellConfig):
        self.client = Client(session, config.prefix)
        self.max_pixels = 4 * config.camera.intrinsics.width * config.camera.intrinsics.height

    def capture(self) -> np.ndarray:
        return self._render({})

    def preview(self) -> np.ndarray:
        """A stream's frame: a quarter of the width and height, a sixteenth of a photo's render,
        which in the arm's process holds everything else up while it runs."""
        return self._render({"size": PREVIEW_SIZE})

    def _render(self, request: dict) -> np.ndarray:
        reply = self.client.call("sim", "render", request, timeout=10.0)
        if not isinstance(reply, Binary):
            raise NotReady(f"the twin answered a render with {type(reply).__name__}, not an image")
        return decode_image(reply.data, self.max_pixels)

    def close(self) -> None:
        pass

