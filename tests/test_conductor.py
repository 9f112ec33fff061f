"""The conductor: whole rounds through Zenoh on the twin, its journal, and its failure states."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import pytest

from services.conductor.robot import SERVICES, play_round, start_cell
from services.conductor.round import expected_places
from services.core.config import CellConfig, ZenohConfig, ZenohMode, load_config
from services.core.zservice import Client, open_session, wait_until
from conftest import ROOT, free_port

MODEL = ROOT / "models" / "cards-detector.onnx"
needs_model = pytest.mark.skipif(not MODEL.exists(), reason="the shipped detector model is not built yet")


def cell_config(tmp_path: Path, **conductor) -> CellConfig:
    config = load_config(ROOT / "configs/sim.toml")
    return replace(config, detector=replace(config.detector, model=str(MODEL), annotated_dir=str(tmp_path / "det")),
                   conductor=replace(config.conductor, journal=str(tmp_path / "journal.sqlite"),
                                     out_dir=str(tmp_path / "run"), **conductor))


def check_report(report: dict, world: dict) -> None:
    assert report["every_card_placed"]
    assert sorted(report["read"]) == sorted(report["deal"])
    assert report["final"] == world["cards"]
    for card, where in expected_places(report["arrangement"]).items():
        assert world["cards"][card] == where
    assert report["timings"]["get_cards"]["robot_s"] > 30 and report["timings"]["play"]["robot_s"] > 30


@needs_model
def test_a_full_round_in_one_process(tmp_path):
    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack)
        state = play_round(client, seed=7, timeout_s=600)
        assert state["phase"] == "done", state.get("last_error")
        report = json.loads(Path(state["report"]).read_text())
        check_report(report, client.state("sim"))
        assert (tmp_path / "run" / "hands.png").exists() and (tmp_path / "run" / "detection.jpg").exists()


def test_an_unread_rack_waits_for_a_person(tmp_path):
    """With a detector that reads nothing, the round asks a person, who gives the cards."""
    import torch

    from services.detector.model import CornerNet
    from services.detector.train import export_onnx

    torch.manual_seed(0)
    blind = export_onnx(CornerNet(), tmp_path / "blind.onnx")
    config = cell_config(tmp_path, photo_attempts=2)
    config = replace(config, detector=replace(config.detector, model=str(blind)))
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack)
        assert wait_until(lambda: all(client.alive(s) for s in SERVICES), 20)
        dealt = client.call("sim", "deal", {"seed": 3})["dealt"]
        client.call("conductor", "start", {"cards": dealt})
        assert wait_until(lambda: client.state("conductor")["phase"] == "waiting_for_person", 120, 0.2)
        state = client.state("conductor")
        assert "could not be read after 2 photos" in state["hold"]["reason"]
        by_slot = [dealt[12 - s] for s in range(13)]  # the last card dealt was taken first
        client.call("conductor", "confirm", {"read": by_slot})
        assert wait_until(lambda: client.state("conductor")["phase"] == "done", 120, 0.2)
        world = client.state("sim")["cards"]
        arrangement = client.state("conductor")["arrangement"]
        for card, where in expected_places(arrangement).items():
            assert world[card] == where


def test_a_bad_start_request_is_refused(tmp_path):
    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack, services=("conductor",))
        assert wait_until(lambda: client.alive("conductor"), 10)
        from services.core.errors import RemoteError

        with pytest.raises(RemoteError) as err:
            client.call("conductor", "start", {"cards": ["AS"] * 13})
        assert err.value.code == "bad_request" and "AS is given twice" in err.value.message
        with pytest.raises(RemoteError) as err:
            client.call("conductor", "pause")
        assert err.value.code == "not_ready"
