"""The TMvision camera backend over real HTTP on 127.0.0.1: TMflow's checks, posts answered with
the detector's read as annotations, malformed posts answered as the TM driver answers; and the
photo's whole way on the emulated cell: the camera asks the arm's vision job, the arm sends it
through the Modbus mailbox, the TM emulator photographs the twin and posts the JPEG as TMflow
would, and the camera answers with it (a stray post never does, a robot that posts nothing is a
timeout, a post that finds no server a named error)."""
from __future__ import annotations

import json
import time
import urllib.request
import uuid
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from services.core.config import CameraBackend, CellConfig, TmVisionConfig, load_config
from services.core.errors import NotReady, RemoteError
from services.core.zservice import Binary, Client, wait_until
from tests.conftest import ROOT, free_port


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
    with pytest.raises(NotReady, match="no picture from the robot's camera yet"):
        cam.preview()
    reply = request(f"{base}/api/DET?model_id=m", body, kind)
    assert reply["message"] == "success" and reply["annotations"] == []  # no detector on this bus: an empty read
    assert cam.latest.shape == (48, 64, 3) and cam.preview() is cam.latest  # the stream shows it, asks for nothing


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


@pytest.fixture
def tm_cell(sessions, tmp_path):
    """configs/sim-modbus.toml on free ports: the twin and its TM emulator, the arm over Modbus,
    the camera with camera.backend = "tmvision"; the frames the camera publishes are collected."""
    from services.arm.service import ArmService
    from services.camera.service import CameraService
    from sim.emulator import ControllerEmulator
    from sim.twin import Twin

    config = load_config(ROOT / "configs/sim-modbus.toml")
    port = free_port()
    config = replace(config, arm=replace(config.arm, modbus=replace(config.arm.modbus, port=port),
                                         ops=str(tmp_path / "arm-ops.sqlite")),
                     camera=replace(config.camera, tmvision=TmVisionConfig(port=free_port(), timeout_s=2.0)),
                     sim=replace(config.sim, emulator_listen=("127.0.0.1", port)))
    twin = Twin(config)
    emulator = ControllerEmulator(config, twin)
    arm, camera = ArmService(sessions(), config), CameraService(sessions(), config)
    client = Client(sessions(), config.prefix)
    frames = []
    subscriber = client.session.declare_subscriber(f"{config.prefix}/camera/frame", frames.append)
    assert wait_until(lambda: client.state("arm")["connected"], 10)
    yield SimpleNamespace(config=config, twin=twin, emulator=emulator, camera=camera.camera, client=client,
                          frames=frames, base=f"http://127.0.0.1:{config.camera.tmvision.port}")
    subscriber.undeclare()
    camera.close()
    arm.close()
    emulator.close()
    twin.close()


def capture_error(client: Client) -> RemoteError:
    with pytest.raises(RemoteError) as err:
        client.call("camera", "capture", timeout=20)
    return err.value


def test_a_capture_is_the_twins_photo_that_the_emulator_posts_over_http(tm_cell):
    tm_cell.client.call("arm", "photo_pose", timeout=30)
    frame = tm_cell.client.call("camera", "capture", timeout=20)
    assert isinstance(frame, Binary) and (frame.meta["width"], frame.meta["height"]) == (1280, 960)
    assert [name for _, name in tm_cell.emulator.executed][-1] == "VISION_JOB"
    photo = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(photo.astype(int) - tm_cell.twin.render()).mean() < 3  # from where the arm stands, twice a JPEG
    assert wait_until(lambda: len(tm_cell.emulator.vision_replies) == 1, 10)
    assert tm_cell.emulator.vision_replies[0] == {"message": "success", "annotations": [], "result": None}
    posted = lambda: [f for f in tm_cell.frames if json.loads(f.attachment.to_bytes()).get("posted")]  # noqa: E731
    assert wait_until(lambda: len(posted()) == 1, 5) and str(posted()[0].encoding).startswith("image/jpeg")


def test_a_stray_post_never_answers_a_capture_and_a_robot_that_posts_nothing_is_a_timeout(tm_cell):
    body, kind = multipart({"file": ("stray.jpg", jpeg(np.full((40, 40, 3), 200, np.uint8)))})
    assert request(f"{tm_cell.base}/api/DET?model_id=m", body, kind)["message"] == "success"
    tm_cell.emulator.set_vision_posting(False)
    error = capture_error(tm_cell.client)
    assert error.code == "timeout" and "no image from the robot's camera within 2 s" in error.message
    assert f"Vision node must post to {tm_cell.base}/api/DET" in error.message
    assert [name for _, name in tm_cell.emulator.executed] == ["VISION_JOB"]  # the job ran; no photo came
    assert tm_cell.camera.latest.shape == (40, 40, 3)  # the stray post is the latest frame all the same
    tm_cell.emulator.set_vision_posting(True)
    assert tm_cell.client.call("camera", "capture", timeout=20).meta["width"] == 1280


def test_a_post_that_finds_no_server_is_a_named_error_at_once_and_no_fault(tm_cell):
    tm_cell.emulator.vision_url = f"http://127.0.0.1:{free_port()}/api/DET?model_id=cards"  # nothing listens
    asked = time.monotonic()
    error = capture_error(tm_cell.client)
    assert time.monotonic() - asked < tm_cell.config.camera.tmvision.timeout_s  # said, not waited out
    assert error.code == "vision_failed" and "Vision node could not deliver its photo" in error.message
    assert tm_cell.client.state("arm")["fault"] is None  # no motion was stopped: the next photo may go
    tm_cell.emulator.vision_url = f"{tm_cell.base}/api/DET?model_id=cards"
    assert tm_cell.client.call("camera", "capture", timeout=20).meta["width"] == 1280


def test_the_twin_arm_runs_no_tmflow_so_it_has_no_vision_job(sessions, tmp_path):
    from services.arm.service import ArmService

    config = replace(CellConfig(), arm=replace(CellConfig().arm, ops=str(tmp_path / "ops.sqlite")),
                     sim=replace(CellConfig().sim, world=str(tmp_path / "world.json")))
    arm = ArmService(sessions(), config)
    try:
        with pytest.raises(RemoteError) as err:
            Client(sessions(), config.prefix).call("arm", "vision_job", timeout=10)
        assert err.value.code == "bad_config" and "runs no TMflow project" in err.value.message
    finally:
        arm.close()
