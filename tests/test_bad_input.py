"""Bad numbers never reach the arm, and bad configs, endpoints, model files, tables and images end
in one clear error naming what was wrong."""
from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import zenoh

from services.core.config import CellConfig, load_config
from services.core.errors import BadRequest, ConfigError, RemoteError
from services.core.images import decode_image
from services.core.zservice import Binary, Client, wait_until
from tests.conftest import ROOT, python_command


@pytest.fixture
def arm(sessions):
    from services.arm.service import ArmService

    config = CellConfig()
    service = ArmService(sessions(), config)
    session = sessions()
    client = Client(session, config.prefix)
    assert wait_until(lambda: client.alive("arm"), 5)
    yield client, session, config
    service.close()


def raw_call(session, key: str, text: str) -> dict:
    replies = list(session.get(key, payload=text.encode(), encoding=zenoh.Encoding.APPLICATION_JSON, timeout=10))
    assert replies, key
    reply = replies[0]
    sample = reply.ok if reply.ok is not None else reply.err
    return json.loads(sample.payload.to_bytes())


def test_bad_numbers_are_refused_before_anything_moves(arm):
    client, session, config = arm
    before = client.state("arm")
    key = f"{config.prefix}/arm/@cmd/move"
    for text, expected in (('{"pose": [400, 0, 300, 180, 0, 1e20]}', "rz 1e+20 is outside"),
                           ('{"pose": [400, 0, 300, 180, 0, Infinity]}', "expected a finite number"),
                           ('{"pose": [400, 0, NaN, 180, 0, 0]}', "expected a finite number"),
                           ('{"joints": [0, 0, 1e400, 0, 0, 0]}', "expected a finite number")):
        reply = raw_call(session, key, text)
        assert reply["error"] == "bad_request" and expected in reply["message"], (text, reply)
    huge = json.dumps({"pose": list(range(3_000_000))})
    reply = raw_call(session, key, huge)
    assert reply["error"] == "bad_request" and len(reply["message"]) < 300
    with pytest.raises(RemoteError) as err:
        client.call("arm", "photo_pose", {"offset": [0, 0, 0, 0, 0, 90]})
    assert err.value.code == "bad_request" and "at most 20 degrees" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("sim", "deal", {"seed": -1})
    assert err.value.code == "bad_request" and "seed: expected at least 0" in err.value.message
    after = client.state("arm")
    assert after["joints"] == before["joints"] and after["robot_time_s"] == before["robot_time_s"]


@pytest.mark.parametrize("toml, key", [
    ("[detector]\nconfidence = 7\n", "detector.confidence: expected more than 0 and at most 1, got 7"),
    ("[conductor]\nphoto_attempts = 0\n", "conductor.photo_attempts: expected at least 1"),
    ("[arm]\nbackend = \"modbus\"\n[arm.modbus]\nport = 70000\n", "arm.modbus.port: expected at least 1 and at most 65535"),
    ("[camera]\nbackend = \"sim\"\n[camera.intrinsics]\nfov_y_deg = nan\n", "camera.intrinsics.fov_y_deg: expected a finite number"),
    ("[zenoh]\nconnect = [\"127.0.0.1:7447\"]\n", "zenoh.connect: endpoint '127.0.0.1:7447' is not of the form"),
    ("[router]\nlisten = [\"tcp/127.0.0.1:port\"]\n", "router.listen: endpoint 'tcp/127.0.0.1:port': expected host:port"),
])
def test_every_number_and_endpoint_of_the_config_is_checked_at_load(tmp_path, toml, key):
    path = tmp_path / "cell.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert key in str(err.value)


def test_a_garbage_endpoint_on_the_command_line_is_a_usage_error():
    import subprocess

    done = subprocess.run(python_command("-m", "services.core.router", "--listen", "garbage"), capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "endpoint 'garbage' is not of the form protocol/host:port" in done.stderr


def test_a_fine_tune_with_a_bad_replay_deck_is_one_line_naming_it(tmp_path):
    import subprocess

    from services.core.decks import SHIPPED_DECKS
    from services.detector.inference import SHIPPED_MODEL

    fine_tune = ["--decks", str(SHIPPED_DECKS / "sylly"), "--from", str(SHIPPED_MODEL), "--minutes", "5",
                 "--out", str(tmp_path / "ft")]
    for extra, said in (([*fine_tune, "--replay", "knoll", "nowhere"], "'nowhere' is neither a deck folder"),
                        (["--replay", "knoll"], "train --replay goes with --decks DECK_DIR")):
        done = subprocess.run(python_command("-m", "services.detector.cli", "train", *extra), capture_output=True,
                              text=True, timeout=120, cwd=ROOT)
        assert done.returncode != 0 and "Traceback" not in done.stderr and said in done.stderr, done.stderr
    assert not (tmp_path / "ft").exists()


def test_a_broken_model_file_is_one_line_naming_it(tmp_path):
    from services.detector.inference import SHIPPED_RACK_MODEL, Model

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(SHIPPED_RACK_MODEL.read_bytes()[:5000])
    for runtime in ("onnxruntime", "opencv"):
        with pytest.raises(ConfigError, match="broken.onnx: not"):
            Model(broken, runtime=runtime)
    with pytest.raises(ConfigError, match="unknown detector runtime 'tensorrt'"):
        Model(SHIPPED_RACK_MODEL, runtime="tensorrt")


def test_broken_strategy_tables_are_one_line_naming_the_file(tmp_path):
    from services.strategy.tables import WinTables

    with pytest.raises(ConfigError, match="gone.npz: no win-probability tables"):
        WinTables.load(tmp_path / "gone.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ConfigError, match="bad.npz: not win-probability tables"):
        WinTables.load(bad)


def test_an_oversized_image_is_refused_from_its_header():
    photo = np.zeros((1200, 1000, 3), np.uint8)
    for ext in (".jpg", ".png"):
        data = cv2.imencode(ext, photo)[1].tobytes()
        assert decode_image(data, 1_200_000).shape == (1200, 1000, 3)
        with pytest.raises(BadRequest, match="1000 x 1200 pixels is larger than the 1,000,000 pixels"):
            decode_image(data, 1_000_000)
    with pytest.raises(BadRequest, match="not a decodable image"):
        decode_image(b"\xff\xd8 not really", 1_000_000)


def test_the_detector_service_refuses_a_photo_over_its_limit(sessions, tmp_path):
    from services.detector.service import DetectorService

    config = CellConfig()
    config = replace(config, detector=replace(config.detector, annotated_dir=str(tmp_path), max_image_pixels=100_000))
    service = DetectorService(sessions(), config)
    try:
        jpeg = cv2.imencode(".jpg", np.zeros((960, 1280, 3), np.uint8))[1].tobytes()
        with pytest.raises(RemoteError) as err:
            Client(sessions(), config.prefix).call("detector", "detect", Binary(jpeg), timeout=30)
        assert err.value.code == "bad_request" and "1280 x 960 pixels is larger" in err.value.message
        assert Client(sessions(), config.prefix).state("detector")["detections"] == 0
    finally:
        service.close()
