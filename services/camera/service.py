"""The camera service: ``{prefix}/camera/@cmd/capture`` replies a JPEG; ``@cmd/stream``
turns publishing of frames on ``{prefix}/camera/frame`` on or off. A backend whose pictures come
by themselves (TMvision: every photo the robot posts) has them published there as they come."""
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


# the stream takes at most this share of the camera's time (on the twin: of the arm's process,
# which a render holds up whole), so a round, and a capture, never starve behind it
STREAM_SHARE = 0.25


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
        self._asked = 0  # captures waiting for the backend: the stream lets them go first
        self._hz = config.camera.stream_hz
        self.service = Service(session, config.prefix, "camera", {**self._state(), "stream_error": None})
        if hasattr(self.camera, "on_post"):
            self.camera.on_post = self._posted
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

    def _frame(self, stream: bool = False) -> Binary:
        grab = getattr(self.camera, "preview", self.camera.capture) if stream else self.camera.capture
        with self._capturing:
            image = grab()
            self.frames += 1
            number = self.frames
        return self._jpeg(image, frame=number)

    def _jpeg(self, image, **meta) -> Binary:
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.config.camera.jpeg_quality])
        if not ok:
            raise BadRequest("the frame could not be encoded")
        h, w = image.shape[:2]
        return Binary(jpeg.tobytes(), "image/jpeg", {"width": w, "height": h, **meta, "time": time.time()})

    def _posted(self, image) -> None:
        self.service.publish("frame", self._jpeg(image, posted=True), block=True)

    def capture(self) -> Binary:
        self._asked += 1  # only the capture worker writes it
        try:
            frame = self._frame()
        finally:
            self._asked -= 1
        self._publish_state()
        return frame

    def stream(self, request: StreamRequest) -> dict:
        self._hz = request.hz
        self._publish_state()
        return {"stream_hz": self._hz}

    def _stream_loop(self) -> None:
        while not self._stop.is_set():
            hz = self._hz  # once per frame: a stream verb may set 0 while a frame is made
            if hz <= 0 or self._asked:
                self._stop.wait(0.1 if hz <= 0 else 0.005)
                continue
            started = time.monotonic()
            try:
                self.service.publish("frame", self._frame(stream=True))
                self.service.update_state(stream_error=None, frames=self.frames)
            except Exception as exc:  # a bad frame never stops the stream; the state tells of it
                self.service.log.warning("stream frame failed: %s", exc)
                self.service.update_state(stream_error=f"{type(exc).__name__}: {exc}")
            cost = time.monotonic() - started
            self._stop.wait(max(1.0 / hz - cost, cost * (1 / STREAM_SHARE - 1)))

    def close(self) -> None:
        self._stop.set()
        self._streamer.join(timeout=2)
        self.service.close()
        self.camera.close()


def main(argv=None) -> int:
    return run_service("poker-camera", "camera service", CameraService, argv)
