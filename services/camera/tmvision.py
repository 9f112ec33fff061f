"""The TM5-900's own eye-in-hand camera, as TMflow delivers its pictures: the Vision node posts
every image it takes to an external-detection HTTP server on the PC (``POST /api/DET?model_id=``
with the image as the form file ``file``; ``GET /api`` and ``GET /api/status`` are TMflow's
checks). This backend is that server. ``capture`` asks the arm to run the TMflow vision job (a
mailbox command) and waits for the image the robot posts next; an image that arrives unasked is
kept as the latest frame, never taken for the answer to a later capture. Each post is answered
with the detector's read of it as TMflow ``annotations``, so the robot's screen shows what the PC
saw; a post that cannot be read gets an empty list, never an HTTP error that would stop the
TMflow project.
"""
from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable

import cv2
import numpy as np
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route

from services.core.config import CellConfig
from services.core.errors import NotReady, PokerError, Timeout
from services.core.web import WebServer
from services.core.zservice import Binary, Client

FAIL = "fail"


def annotations(read: dict) -> list[dict]:
    """The detector's read as TMflow's external-detection annotations (pixels of the posted image)."""
    out = []
    for card in read.get("cards", []):
        x1, y1, x2, y2 = card["box"]
        out.append({"label": card["card"], "score": card["confidence"], "box_cx": round((x1 + x2) / 2, 1),
                    "box_cy": round((y1 + y2) / 2, 1), "box_w": round(x2 - x1, 1), "box_h": round(y2 - y1, 1),
                    "rotation": 0})
    return out


class TmVisionCamera:
    def __init__(self, session, config: CellConfig):
        self.settings = config.camera.tmvision
        self.client = Client(session, config.prefix) if session is not None else None
        self.on_post: Callable[[np.ndarray], None] = lambda image: None  # the service publishes each post
        self._posted = threading.Condition()
        self._latest: np.ndarray | None = None
        self._count = 0
        self._jobs = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tmvision-job")  # one vision job at a time
        self.web = WebServer(self._app(), self.settings.host, self.settings.port, "camera.tmvision.host, port")
        self.web.start()

    @property
    def url(self) -> str:
        return f"http://{self.settings.host}:{self.web.port}/api/DET?model_id=cards"

    # --- the HTTP face TMflow talks to ------------------------------------------------------------
    def _app(self) -> Starlette:
        return Starlette(routes=[
            Route("/api", lambda r: JSONResponse({"result": "api", "message": "running"})),
            Route("/api/status", lambda r: JSONResponse({"result": "status", "message": "im ok"})),
            Route("/api/{method}", self._post, methods=["POST"]),
        ])

    async def _post(self, request: Request) -> JSONResponse:
        method = request.path_params["method"]
        if method not in ("DET", "CLS"):
            return JSONResponse({"message": FAIL, "result": f"method {method} not supported (DET or CLS)"})
        if not request.query_params.get("model_id"):
            return JSONResponse({"message": FAIL, "result": "model_id required"})
        try:
            form = await request.form()
        except Exception as exc:  # a body that is not a multipart form: TMflow gets an answer, not a 4xx
            return JSONResponse({"message": FAIL, "result": f"not a multipart form ({str(exc)[:80]})"})
        upload = form.get("file")
        if upload is None or not hasattr(upload, "read"):
            return JSONResponse({"message": FAIL, "result": "no image in the form field 'file'"})
        data = await upload.read()
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            return JSONResponse({"message": FAIL, "result": f"the {len(data)} bytes of 'file' are not an image"})
        self._keep(image)
        await run_in_threadpool(self.on_post, image)
        marks = await run_in_threadpool(self._read, data)
        if method == "CLS":
            best = max(marks, key=lambda a: a["score"], default=None)
            return JSONResponse({"message": "success", "result": best["label"] if best else None,
                                 "score": best["score"] if best else 0.0})
        return JSONResponse({"message": "success", "annotations": marks, "result": None})

    def _keep(self, image: np.ndarray) -> None:
        with self._posted:
            self._latest = image
            self._count += 1
            self._posted.notify_all()

    def _read(self, jpeg: bytes) -> list[dict]:
        if self.client is None:
            return []
        try:
            return annotations(self.client.call("detector", "detect", Binary(jpeg, "image/jpeg"),
                                                timeout=self.settings.timeout_s))
        except PokerError:  # no detector, or it could not read the image: TMflow still gets its answer
            return []

    # --- the camera -------------------------------------------------------------------------------
    @property
    def latest(self) -> np.ndarray | None:
        with self._posted:
            return self._latest

    def capture(self) -> np.ndarray:
        """Ask the robot to take a picture and wait for the one it posts next. The vision job's
        reply is not waited for: the robot's job ends only once its post is answered with the
        detector's read, and that read may wait behind the very detect that asked this capture."""
        with self._posted:
            asked_after = self._count
        job = self._jobs.submit(self._vision_job)
        job.add_done_callback(self._job_ended)
        deadline = time.monotonic() + self.settings.timeout_s
        with self._posted:
            while self._count == asked_after:
                if job.done() and job.exception() is not None:
                    raise job.exception()  # the arm refused it, or the robot's job failed
                left = deadline - time.monotonic()
                if left <= 0:
                    raise Timeout(f"no image from the robot's camera within {self.settings.timeout_s:g} s: TMflow's "
                                  f"Vision node must post to {self.url}")
                self._posted.wait(left)
            return self._latest

    def preview(self) -> np.ndarray:
        """The stream's frame: the robot's latest posted picture. Asking the robot for a picture per
        frame would run a vision job per frame between the round's own."""
        image = self.latest
        if image is None:
            raise NotReady(f"no picture from the robot's camera yet (TMflow's Vision node posts to {self.url})")
        return image

    def _vision_job(self) -> None:
        if self.client is not None:
            self.client.call("arm", "vision_job", {}, timeout=self.settings.timeout_s)

    def _job_ended(self, job: Future) -> None:
        with self._posted:
            self._posted.notify_all()

    def close(self) -> None:
        self.web.stop()
        self._jobs.shutdown(wait=False, cancel_futures=True)
