"""Frames from the twin: asks ``{prefix}/sim/@cmd/render`` at the arm's eye-in-hand pose."""
from __future__ import annotations

import cv2
import numpy as np

from services.core.config import CellConfig
from services.core.errors import NotReady
from services.core.zservice import Binary, Client


class TwinCamera:
    def __init__(self, session, config: CellConfig):
        self.client = Client(session, config.prefix)

    def capture(self) -> np.ndarray:
        reply = self.client.call("sim", "render", {}, timeout=10.0)
        if not isinstance(reply, Binary):
            raise NotReady(f"the twin answered a render with {type(reply).__name__}, not an image")
        return decode_jpeg(reply.data)

    def close(self) -> None:
        pass


def decode_jpeg(data: bytes) -> np.ndarray:
    from services.core.errors import BadRequest

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise BadRequest(f"payload of {len(data)} bytes is not a decodable image")
    return image
