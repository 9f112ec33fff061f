"""The camera's OpenCV and folder backends on real image files, and its service over Zenoh."""
from __future__ import annotations

import json
import threading
from dataclasses import replace

import cv2
import numpy as np
import pytest

from services.camera.service import CameraService
from services.core.config import CameraBackend, CameraConfig, CellConfig
from services.core.errors import ConfigError, NotReady
from services.core.zservice import Binary, Client, wait_until


def frames(n=3, size=(320, 240)):
    return [np.full((size[1], size[0], 3), 40 * (i + 1), np.uint8) for i in range(n)]


def test_folder_backend_replays_images_in_name_order(tmp_path):
    from services.camera.files import FolderCamera

    for i, image in enumerate(frames()):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), image)
    camera = FolderCamera(CameraConfig(backend=CameraBackend.FILES, folder=str(tmp_path)))
    seen = [int(camera.capture()[0, 0, 0]) for _ in range(4)]
    assert seen == [40, 80, 120, 40]
    with pytest.raises(ConfigError, match="no images"):
        FolderCamera(CameraConfig(backend=CameraBackend.FILES, folder=str(tmp_path / "none")))


def test_opencv_backend_reads_a_video_file(tmp_path):
    from services.camera.opencv import OpenCVCamera

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (320, 240))
    for image in frames():
        writer.write(image)
    writer.release()
    camera = OpenCVCamera(CameraConfig(backend=CameraBackend.OPENCV, device=str(path)))
    assert camera.capture().shape == (240, 320, 3)
    camera.close()
    with pytest.raises(NotReady, match="cannot open"):
        OpenCVCamera(CameraConfig(backend=CameraBackend.OPENCV, device=str(tmp_path / "missing.avi")))


def test_camera_service_captures_and_streams(sessions, tmp_path):
    for i, image in enumerate(frames()):
        cv2.imwrite(str(tmp_path / f"{i:02d}.jpg"), image)
    config = replace(CellConfig(), camera=CameraConfig(backend=CameraBackend.FILES, folder=str(tmp_path)))
    service = CameraService(sessions(), config)
    client = Client(sessions(), config.prefix)
    assert wait_until(lambda: client.alive("camera"), 5)
    photo = client.call("camera", "capture")
    assert isinstance(photo, Binary) and photo.encoding == "image/jpeg" and photo.meta["width"] == 320
    got = []
    sub = client.session.declare_subscriber(f"{config.prefix}/camera/frame", lambda s: got.append(str(s.encoding)))
    client.call("camera", "stream", {"hz": 20})
    assert wait_until(lambda: len(got) >= 3, 5)
    client.call("camera", "stream", {"hz": 0})
    assert got[0] == "image/jpeg" and client.state("camera")["frames"] >= 4
    sub.undeclare()
    service.close()


def folder_service(sessions, folder):
    config = replace(CellConfig(), camera=CameraConfig(backend=CameraBackend.FILES, folder=str(folder)))
    service = CameraService(sessions(), config)
    client = Client(sessions(), config.prefix)
    assert wait_until(lambda: client.alive("camera"), 5)
    return service, client


def test_the_stream_and_a_capture_never_use_the_backend_at_once(sessions, tmp_path):
    """The stream's capture is held open in the backend (a hook on the folder camera) while a
    capture command comes in: it must wait for the backend, and every frame gets its own number."""
    from services.camera.files import FolderCamera

    class HeldOpen(FolderCamera):
        def __init__(self, config):
            super().__init__(config)
            self.inside, self.most, self.calls = 0, 0, 0
            self.count_lock, self.second = threading.Lock(), threading.Event()

        def capture(self):
            with self.count_lock:
                self.inside, self.calls = self.inside + 1, self.calls + 1
                self.most, first = max(self.most, self.inside), self.calls == 1
                if self.inside > 1:
                    self.second.set()
            try:
                if first:
                    self.second.wait(2)  # until a second capture comes in beside it, or 2 s pass
                return super().capture()
            finally:
                with self.count_lock:
                    self.inside -= 1

    for i, image in enumerate(frames()):
        cv2.imwrite(str(tmp_path / f"{i:02d}.jpg"), image)
    service, client = folder_service(sessions, tmp_path)
    service.camera = camera = HeldOpen(service.config.camera)
    numbers = []
    sub = client.session.declare_subscriber(f"{service.config.prefix}/camera/frame",
                                            lambda s: numbers.append(json.loads(s.attachment.to_bytes())["frame"]))
    client.call("camera", "stream", {"hz": 30})
    assert wait_until(lambda: camera.inside == 1, 5)
    numbers.append(client.call("camera", "capture", timeout=10).meta["frame"])
    client.call("camera", "stream", {"hz": 0})
    assert camera.most == 1
    assert wait_until(lambda: len(numbers) >= 2, 5) and len(numbers) == len(set(numbers))
    sub.undeclare()
    service.close()


def test_a_failing_stream_shows_in_the_state(sessions, tmp_path):
    cv2.imwrite(str(tmp_path / "00.jpg"), frames(1)[0])
    (tmp_path / "01.jpg").write_bytes(b"not a jpeg")
    service, client = folder_service(sessions, tmp_path)
    assert client.state("camera")["stream_error"] is None
    client.call("camera", "stream", {"hz": 20})
    assert wait_until(lambda: "not a readable image" in (client.state("camera")["stream_error"] or ""), 5)
    client.call("camera", "stream", {"hz": 0})
    service.close()


def test_the_state_counts_the_frames_while_it_streams(sessions, tmp_path):
    """No capture asked: the stream's own frames show in the state as they go."""
    for i, image in enumerate(frames()):
        cv2.imwrite(str(tmp_path / f"{i:02d}.jpg"), image)
    service, client = folder_service(sessions, tmp_path)
    client.call("camera", "stream", {"hz": 20})
    assert wait_until(lambda: client.state("camera")["frames"] >= 3, 10)
    client.call("camera", "stream", {"hz": 0})
    service.close()


def test_a_stream_at_30_hz_on_the_twin_sends_previews_beside_the_arm(tmp_path):
    """A twin photo holds the arm's process up whole while it renders: the stream sends a quarter
    of the width and height (a sixteenth of the render) while the arm takes the 13 cards, and a
    capture (the round's photo) stays full size."""
    from contextlib import ExitStack

    from services.conductor.robot import start_cell
    from conftest import free_port
    from test_conductor import cell_config

    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack, services=("arm", "camera"))
        sizes = []
        sub = client.session.declare_subscriber(f"{config.prefix}/camera/frame",
                                                lambda s: sizes.append(json.loads(s.attachment.to_bytes())["width"]))
        stack.callback(sub.undeclare)
        dealt = client.call("sim", "deal", {"seed": 4})["dealt"]
        client.call("camera", "stream", {"hz": 30})
        for slot in range(13):
            client.call("arm", "get_card", {"slot": slot}, timeout=60)
        assert wait_until(lambda: len(sizes) >= 2, 20)
        client.call("camera", "stream", {"hz": 0})
        cards = client.state("sim")["cards"]
        assert all(cards[dealt[12 - s]] == {"where": "rack", "slot": s} for s in range(13))
        assert set(sizes) == {config.camera.intrinsics.width // 4}
        assert client.call("camera", "capture", timeout=30).meta["width"] == config.camera.intrinsics.width
