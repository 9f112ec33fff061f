"""The TMvision camera backend over real HTTP on 127.0.0.1: TMflow's checks, posts answered with
the detector's read as annotations, malformed posts answered as the TM driver answers, and a stray
post that never answers a later capture."""
from __future__ import annotations

import json
import urllib.request
import uuid
from dataclasses import replace

import cv2
import numpy as np
import pytest

from services.core.config import CameraBackend, CellConfig, TmVisionConfig
from services.core.errors import Timeout
from tests.conftest import free_port


def multipart(fields: dict[str, tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts = []
    for name, (filename, data) in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
                     f"Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def request(url: str, body: bytes | None = None, content_type: str = "application/octet-stream") -> dict:
    req = urllib.request.Request(url, data=body, headers={"Content-Type": content_type} if body is not None else {})
    with urllib.request.urlopen(req, timeout=20) as reply:
        assert reply.status == 200
        return json.loads(reply.read())


def tm_config(**changes) -> CellConfig:
    config = CellConfig()
    camera = replace(config.camera, backend=CameraBackend.TMVISION,
                     tmvision=TmVisionConfig(port=free_port(), timeout_s=changes.pop("timeout_s", 5.0)))
    return replace(config, camera=camera)


@pytest.fixture
def camera(sessions):
    from services.camera.tmvision import TmVisionCamera

    config = tm_config(timeout_s=1.0)
    cam = TmVisionCamera(sessions(), config)
    yield cam, f"http://127.0.0.1:{config.camera.tmvision.port}"
    cam.close()


def jpeg(image: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", image)[1].tobytes()


def test_tmflow_checks_and_malformed_posts_are_answered_and_the_server_stays_up(camera):
    cam, base = camera
    assert request(f"{base}/api") == {"result": "api", "message": "running"}
    assert request(f"{base}/api/status") == {"result": "status", "message": "im ok"}
    body, kind = multipart({"file": ("a.jpg", jpeg(np.zeros((48, 64, 3), np.uint8)))})
    assert request(f"{base}/api/DET", body, kind) == {"message": "fail", "result": "model_id required"}
    nothing, kind2 = multipart({"other": ("a.jpg", b"x")})
    assert "no image in the form field 'file'" in request(f"{base}/api/DET?model_id=m", nothing, kind2)["result"]
    garbage, kind3 = multipart({"file": ("a.jpg", b"not an image at all")})
    assert "are not an image" in request(f"{base}/api/DET?model_id=m", garbage, kind3)["result"]
    assert request(f"{base}/api/DET?model_id=m", b"plain bytes")["message"] == "fail"
    assert cam.latest is None  # nothing malformed became a frame
    reply = request(f"{base}/api/DET?model_id=m", body, kind)
    assert reply["message"] == "success" and reply["annotations"] == []  # no detector on this bus: an empty read
    assert cam.latest.shape == (48, 64, 3)


def test_a_stray_post_is_the_latest_frame_but_never_the_answer_to_a_capture(camera, sessions):
    cam, base = camera
    from services.core.zservice import Service

    asked = []
    arm = Service(sessions(), CellConfig().prefix, "arm", {})
    arm.command("vision_job", lambda: asked.append(1) or {"done": True})  # a robot that takes no picture
    try:
        body, kind = multipart({"file": ("stray.jpg", jpeg(np.full((40, 40, 3), 200, np.uint8)))})
        request(f"{base}/api/DET?model_id=m", body, kind)
        with pytest.raises(Timeout, match="no image from the robot's camera within 1 s"):
            cam.capture()
        assert asked == [1] and cam.latest.shape == (40, 40, 3)
    finally:
        arm.close()


def test_each_post_is_answered_with_the_detectors_read(sessions, tmp_path):
    """A twin rack photo posted as TMflow would: the annotations are the detector's 13 cards."""
    from services.camera.tmvision import TmVisionCamera
    from services.core.zservice import Binary, Client
    from services.detector.service import DetectorService
    from tests.conftest import twin_rack_photo

    config = tm_config()
    config = replace(config, detector=replace(config.detector, annotated_dir=str(tmp_path)))
    image, cards = twin_rack_photo(12)
    photo = jpeg(image)
    detector = DetectorService(sessions(), config)
    cam = TmVisionCamera(sessions(), config)
    try:
        body, kind = multipart({"file": ("rack.jpg", photo)})
        reply = request(f"http://127.0.0.1:{config.camera.tmvision.port}/api/DET?model_id=cards", body, kind)
        read = Client(sessions(), config.prefix).call("detector", "detect", Binary(photo), timeout=30)
        labels = [a["label"] for a in reply["annotations"]]
        assert labels == [c["card"] for c in read["cards"]] == [str(c) for c in cards]
        first, box = reply["annotations"][0], read["cards"][0]["box"]
        assert first["box_cx"] == pytest.approx((box[0] + box[2]) / 2, abs=0.1)
        assert first["box_w"] == pytest.approx(box[2] - box[0], abs=0.1)
    finally:
        cam.close()
        detector.close()
