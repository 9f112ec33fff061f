"""The camera service: ``{prefix}/camera/@cmd/capture`` replies a JPEG; ``@cmd/stream``
turns publishing of frames on ``{prefix}/camera/frame`` on or off."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import zenoh

from services.core.cli import run_service
from services.core.config import CellConfig
from services.core.errors import BadRequest
from services.core.zservice import Binary, Service
from .backend import make_camera


@dataclass(frozen=True)
class StreamRequest:
    hz: float

    def check(self) -> None:
        if not 0 <= self.hz <= 30:
            raise ValueError(f"hz: expected 0 (off) .. 30, got {self.hz}")


class CameraService:
    def __init__(self, session: zenoh.Session, config: CellConfig):
        self.config = config
        self.camera = make_camera(config, session)
        self.frames = 0
        self._capturing = threading.Lock()  # the capture command and the stream share the backend
        self._hz = config.camera.stream_hz
        self.service = Service(session, config.prefix, "camera", {**self._state(), "stream_error": None})
        self._stop = threading.Event()
        self.service.command("capture", self.capture)
        self.service.command("stream", self.stream, StreamRequest)
        self._streamer = threading.Thread(target=self._stream_loop, name="camera-stream", daemon=True)
        self._streamer.start()

    def _state(self) -> dict:
        return {"backend": self.config.camera.backend.value, "frames": self.frames, "stream_hz": self._hz,
                "width": self.config.camera.intrinsics.width, "height": self.config.camera.intrinsics.height}

    def _publish_state(self) -> None:
        self.service.update_state(**self._state())

    def _frame(self) -> Binary:
        with self._capturing:
            image = self.camera.capture()
            self.frames += 1
            number = self.frames
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.config.camera.jpeg_quality])
        if not ok:
            raise BadRequest("the frame could not be encoded")
        h, w = image.shape[:2]
        return Binary(jpeg.tobytes(), "image/jpeg", {"width": w, "height": h, "frame": number, "time": time.time()})

    def capture(self) -> Binary:
        frame = self._frame()
        self._publish_state()
        return frame

    def stream(self, request: StreamRequest) -> dict:
        self._hz = request.hz
        self._publish_state()
        return {"stream_hz": self._hz}

    def _stream_loop(self) -> None:
        while not self._stop.is_set():
            if self._hz <= 0:
                self._stop.wait(0.1)
                continue
            try:
                self.service.publish("frame", self._frame())
                self.service.update_state(stream_error=None)
            except Exception as exc:  # a bad frame never stops the stream; the state tells of it
                self.service.log.warning("stream frame failed: %s", exc)
                self.service.update_state(stream_error=f"{type(exc).__name__}: {exc}")
            self._stop.wait(1.0 / self._hz)

    def close(self) -> None:
        self._stop.set()
        self._streamer.join(timeout=2)
        self.service.close()
        self.camera.close()


def main(argv=None) -> int:
    return run_service("poker-camera", "camera service", CameraService, argv)
