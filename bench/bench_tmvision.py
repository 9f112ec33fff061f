"""The robot's own camera on the emulated cell: the photo's round trip, from the capture asked of
the camera service (camera.backend = "tmvision") through the arm's vision job, the Modbus mailbox
command, the TM emulator's render of the twin and its HTTP post, to the image in the camera
service, and to the JPEG back at the caller. The detector runs, so every post is answered with
its read as on the real cell. The render and JPEG of the twin alone are timed in the same run.

    python bench/bench_tmvision.py [--n 20]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from services.arm.service import ArmService
from services.camera.service import CameraService
from services.core.config import CellConfig, TmVisionConfig, ZenohConfig, ZenohMode, load_config
from services.core.zservice import Client, open_session, wait_until
from services.detector.service import DetectorService
from sim.emulator import ControllerEmulator
from sim.twin import Twin

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cell_config(folder: Path) -> CellConfig:
    config = load_config(ROOT / "configs/sim-modbus.toml")
    port = free_port()
    return replace(config, arm=replace(config.arm, modbus=replace(config.arm.modbus, port=port),
                                       ops=str(folder / "arm-ops.sqlite")),
                   camera=replace(config.camera, tmvision=TmVisionConfig(port=free_port())),
                   detector=replace(config.detector, annotated_dir=str(folder / "det")),
                   sim=replace(config.sim, emulator_listen=("127.0.0.1", port)))


def figures(name: str, samples: list[float]) -> str:
    ms = np.array(samples) * 1e3
    return f"{name}: p50 {np.percentile(ms, 50):.0f} ms, p95 {np.percentile(ms, 95):.0f} ms"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=20, help="captures")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder, ExitStack() as stack:
        config = cell_config(Path(folder))
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,))))
        session = lambda: stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))))  # noqa: E731
        twin = Twin(config)
        stack.callback(twin.close)
        emulator = ControllerEmulator(config, twin)
        stack.callback(emulator.close)
        for service in (ArmService, DetectorService):
            stack.callback(service(session(), config).close)
        camera = CameraService(session(), config)
        stack.callback(camera.close)
        arrived: list[float] = []
        published = camera.camera.on_post
        camera.camera.on_post = lambda image: (arrived.append(time.perf_counter()), published(image))
        client = Client(session(), config.prefix)
        assert wait_until(lambda: client.state("arm")["connected"], 10)
        client.call("arm", "photo_pose", timeout=30)
        to_image, to_reply = [], []
        for k in range(args.n):
            asked = time.perf_counter()
            client.call("camera", "capture", timeout=30)
            to_reply.append(time.perf_counter() - asked)
            assert wait_until(lambda: len(arrived) == k + 1, 5, 0.001)  # the hook runs just after the capture wakes
            to_image.append(arrived[-1] - asked)
        assert wait_until(lambda: len(emulator.vision_replies) == args.n, 30)
        renders = []
        for _ in range(args.n):
            t = time.perf_counter()
            cv2.imencode(".jpg", twin.render(), [cv2.IMWRITE_JPEG_QUALITY, config.camera.jpeg_quality])
            renders.append(time.perf_counter() - t)
    w, h = config.camera.intrinsics.width, config.camera.intrinsics.height
    print(f"{args.n} captures, {w}x{h}, the emulator posting over HTTP on 127.0.0.1, each post answered with the read")
    print(figures("capture asked -> image in the camera service", to_image))
    print(figures("capture asked -> JPEG back at the caller", to_reply))
    print(figures("the twin's render + JPEG alone (the emulator's photo)", renders))


if __name__ == "__main__":
    main()
