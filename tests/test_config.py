"""Config files: the shipped ones load, each kind of bad file gives its named error."""
from __future__ import annotations

import pytest

from services.core.config import ArmBackend, CameraBackend, load_config
from services.core.errors import ConfigError
from services.core.zservice import zenoh_config
from conftest import ROOT


@pytest.mark.parametrize("name", ["sim.toml", "tm5-900.toml"])
def test_shipped_configs_load(name):
    config = load_config(ROOT / "configs" / name)
    assert config.prefix == "poker/t1"
    zenoh_config(config.zenoh)  # Zenoh accepts the settings


def test_backends_selected_by_config():
    assert load_config(ROOT / "configs/sim.toml").arm.backend is ArmBackend.SIM
    real = load_config(ROOT / "configs/tm5-900.toml")
    assert real.arm.backend is ArmBackend.MODBUS and real.camera.backend is CameraBackend.TMVISION


def bad(tmp_path, text):
    path = tmp_path / "cell.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)
    return str(err.value)


def test_unknown_key(tmp_path):
    msg = bad(tmp_path, '[arm]\nbackend = "sim"\nspeeed_percent = 50\n')
    assert "arm.speeed_percent" in msg and "unknown key" in msg and "speed_percent" in msg


def test_missing_key(tmp_path):
    msg = bad(tmp_path, "[arm]\nspeed_percent = 50\n")
    assert "arm.backend" in msg and "missing key" in msg


def test_bad_enum_value_lists_allowed(tmp_path):
    msg = bad(tmp_path, '[arm]\nbackend = "ros"\n')
    assert "arm.backend" in msg and "'sim'" in msg and "'modbus'" in msg
    for key in ("runtime", "corner_runtime"):
        msg = bad(tmp_path, f'[arm]\nbackend = "sim"\n[detector]\n{key} = "tensorrt"\n')
        assert f"detector.{key}" in msg and "onnxruntime or opencv" in msg and "'tensorrt'" in msg


def test_bad_type(tmp_path):
    msg = bad(tmp_path, '[arm]\nbackend = "sim"\n[arm.modbus]\nport = "502"\n')
    assert "arm.modbus.port" in msg and "integer" in msg


def test_bad_range(tmp_path):
    msg = bad(tmp_path, '[arm]\nbackend = "sim"\nspeed_percent = 500\n')
    assert "arm.speed_percent" in msg and "5..100" in msg


def test_bad_endpoint_and_table(tmp_path):
    assert "zenoh.connect" in bad(tmp_path, '[zenoh]\nconnect = ["127.0.0.1"]\n')
    assert "table" in bad(tmp_path, 'table = "a/b"\n')


def test_not_toml_and_missing_file(tmp_path):
    assert "not valid TOML" in bad(tmp_path, "[arm\n")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_zenoh_json5_file(tmp_path):
    (tmp_path / "zenoh.json5").write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7447"]}, '
                                          'scouting: {multicast: {enabled: false}}}')
    path = tmp_path / "cell.toml"
    path.write_text('[zenoh]\nconfig_file = "zenoh.json5"\n')
    config = load_config(path)
    assert config.zenoh.config_file == str(tmp_path / "zenoh.json5")
    assert '"client"' in zenoh_config(config.zenoh).get_json("mode")
    assert "config_file" in bad(tmp_path, '[zenoh]\nconfig_file = "missing.json5"\n')
