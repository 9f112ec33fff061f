"""The conductor: whole rounds through Zenoh on the twin, its journal, and its failure states."""
from __future__ import annotations

import json
import signal
import subprocess
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import pytest

from services.conductor.robot import SERVICES, play_round, start_cell, start_services
from services.conductor.round import bookkept_places, expected_places, placement_check
from services.core.config import CellConfig, ZenohConfig, ZenohMode, load_config
from services.core.errors import NoSuchService, RemoteError
from services.core.zservice import Client, open_session, wait_until
from services.detector.inference import SHIPPED_DECKS_RACK_MODEL
from conftest import ROOT, free_port

MODEL = SHIPPED_DECKS_RACK_MODEL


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


def test_a_full_round_in_one_process(tmp_path):
    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack)
        state = play_round(client, seed=7, timeout_s=600)
        assert state["phase"] == "done", state.get("last_error")
        report = json.loads(Path(state["report"]).read_text())
        check_report(report, client.state("sim"))
        assert (tmp_path / "run" / "hands.png").exists() and (tmp_path / "run" / "detection.jpg").exists()
        again = play_round(client, seed=8, timeout_s=600)  # a second round in the same cell
        second = json.loads(Path(again["report"]).read_text())
        assert again["round"] == again["report_round"] == second["round"] != report["round"]  # its own report
        check_report(second, client.state("sim"))


def refused(client: Client, request: dict) -> str:
    """The error code of a confirm the conductor refuses."""
    with pytest.raises(RemoteError) as err:
        client.call("conductor", "confirm", request)
    return err.value.code


def test_an_unread_rack_waits_for_a_person_then_for_the_approval(tmp_path):
    """With a detector that reads nothing, the round asks a person, who gives the cards; giving
    them is not approving the hands (conductor.confirm), and a confirm before it is asked for is
    refused, not kept for later. The players dealt (no seed, no cards: a real cell's round), so
    the report checks the bookkeeping and the final rack photo."""
    config = cell_config(tmp_path, photo_attempts=2, confirm=True)
    config = replace(config, detector=replace(config.detector, model=str(blind_model(tmp_path / "blind.onnx"))))
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack)
        assert wait_until(lambda: all(client.alive(s) for s in SERVICES), 20)
        phases = []
        sub = client.session.declare_subscriber("poker/t1/conductor/event/phase",
                                                lambda s: phases.append(json.loads(s.payload.to_bytes())["phase"]))
        stack.callback(sub.undeclare)
        dealt = client.call("sim", "deal", {"seed": 3})["dealt"]
        by_slot = [dealt[12 - s] for s in range(13)]  # the last card dealt was taken first
        client.call("conductor", "start", {})
        assert refused(client, {}) == "not_ready"  # a stray approval, long before the hands exist
        assert wait_until(lambda: phase(client) == "waiting_for_person", 120, 0.2)
        assert "could not be read after 2 photos" in client.state("conductor")["hold"]["reason"]
        assert refused(client, {}) == "not_ready"  # the cards are asked for, not the approval
        client.call("conductor", "confirm", {"read": by_slot})
        assert wait_until(lambda: "confirm the hands" in ((client.state("conductor")["hold"] or {}).get("reason") or ""),
                          60, 0.1)
        assert refused(client, {"read": by_slot}) == "not_ready"
        approved_at = len(phases)
        client.call("conductor", "confirm", {})
        assert wait_until(lambda: phase(client) == "done" and "report" in client.state("conductor"), 120, 0.2)
        assert "playing" not in phases[:approved_at]
        world = client.state("sim")["cards"]
        report = json.loads(Path(client.state("conductor")["report"]).read_text())
        for card, where in expected_places(report["arrangement"]).items():
            assert world[card] == where
        check = report["placement_check"]
        assert report["every_card_placed"] and check["against"] == "bookkeeping" and "bookkeeping only" in check["checked"]
        assert check["left_in_rack"] == [] and Path(check["rack_photo"]).exists()


def test_the_placement_check_sees_a_card_left_in_the_final_rack_photo():
    arrangement = {"front": ["AS", "KS", "QS"], "middle": ["2H", "3H", "4H", "5H", "6H"],
                   "back": ["2C", "3C", "4C", "5C", "6C"]}
    final = expected_places(arrangement)
    photo = {"annotated": "final.jpg", "cards": [{"card": "KS", "confidence": 0.9}, {"card": "7D", "confidence": 0.9},
                                                 {"card": "AS", "confidence": 0.2}]}
    assert placement_check(arrangement, final, "twin", None, 0.5)["every_card_placed"]
    check = placement_check(arrangement, final, "bookkeeping", photo, 0.5)
    assert check["left_in_rack"] == ["KS"] and not check["every_card_placed"] and check["misplaced"] == []
    moved = {**final, "QS": {"where": "table"}}
    assert placement_check(arrangement, moved, "twin", None, 0.5)["misplaced"] == ["QS"]
    kept = [{"card": card, "slot": slot, **where} for slot, (card, where) in enumerate(final.items())]
    assert placement_check(arrangement, bookkept_places(kept), "bookkeeping", None, 0.5)["every_card_placed"]


def test_the_cells_world_is_an_error_when_the_twin_is_missing(tmp_path, sessions):
    """Only a round the twin dealt asks for its world: no twin then is an error, never silence."""
    from services.conductor.cell import ZenohCell
    from services.core.zservice import Service

    service = Service(sessions(), "poker/t1", "conductor")
    cell = ZenohCell(Client(sessions(), "poker/t1"), service, tmp_path)
    try:
        with pytest.raises(NoSuchService):
            cell.world()
    finally:
        cell.close()
        service.close()


def test_a_start_while_the_journals_round_resumes_begins_no_second_round(tmp_path, sessions):
    """The conductor's resume of the journal's unfinished round is held open (a hook on the
    launch); a start sent meanwhile must not begin a second round on the same journal."""
    import threading

    from services.conductor.journal import Journal
    from services.conductor.service import ConductorService

    config = cell_config(tmp_path)
    journal = Journal(config.conductor.journal)
    journal.new_round({"seed": 1, "cards": None})
    journal.close()
    resuming, go_on = threading.Event(), threading.Event()

    class HeldResume(ConductorService):
        def _launch(self, round_id):
            if not resuming.is_set():
                resuming.set()
                go_on.wait(10)
            super()._launch(round_id)

    started = []
    builder = threading.Thread(target=lambda: started.append(HeldResume(sessions(), config)))
    builder.start()
    client = Client(sessions(), config.prefix)
    assert resuming.wait(20) and wait_until(lambda: client.alive("conductor"), 10)
    with pytest.raises(RemoteError) as err:
        client.call("conductor", "start", {"seed": 2}, timeout=2)
    assert err.value.code == "not_ready" and "is starting" in err.value.message  # alive, not yet open for commands
    go_on.set()
    builder.join()
    conductor = started[0]
    try:
        with pytest.raises(RemoteError) as err:
            client.call("conductor", "start", {"seed": 2}, timeout=5)
        assert err.value.code == "not_ready" and "round 1 is still running" in err.value.message
        assert conductor.journal.unfinished_round() == 1
        assert conductor.journal.db.execute("SELECT COUNT(*) FROM rounds").fetchone()[0] == 1
    finally:
        conductor.close()


def test_a_bad_start_request_is_refused(tmp_path):
    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack, services=("conductor",))
        assert wait_until(lambda: client.alive("conductor"), 10)
        with pytest.raises(RemoteError) as err:
            client.call("conductor", "start", {"cards": ["AS"] * 13})
        assert err.value.code == "bad_request" and "AS is given twice" in err.value.message
        with pytest.raises(RemoteError) as err:
            client.call("conductor", "pause")
        assert err.value.code == "not_ready"


def blind_model(path: Path) -> Path:
    """A detector that reads nothing: the round then asks a person for the cards."""
    import torch

    from services.detector.model import CornerNet
    from services.detector.train import export_onnx

    torch.manual_seed(0)
    return export_onnx(CornerNet(), path)


def write_config(tmp_path: Path, model: Path, endpoint: str, extra: str = "") -> Path:
    path = tmp_path / "cell.toml"
    path.write_text(f'table = "t1"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
                    f'[detector]\nmodel = "{model}"\nannotated_dir = "{tmp_path / "det"}"\n'
                    f'[conductor]\njournal = "{tmp_path / "journal.sqlite"}"\nout_dir = "{tmp_path / "run"}"\n'
                    f'photo_attempts = 1\n{extra}')
    return path


def spawn(name: str, config: Path) -> subprocess.Popen:
    return subprocess.Popen([f"poker-{name}", "--config", str(config)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def phase(client: Client) -> str | None:
    """The conductor's phase, or None while no conductor answers (it is being restarted)."""
    try:
        return client.state("conductor")["phase"]
    except NoSuchService:
        return None


def finish_by_hand(client: Client, dealt: list[str]) -> None:
    assert wait_until(lambda: phase(client) == "waiting_for_person", 120, 0.2)
    client.call("conductor", "confirm", {"read": [dealt[12 - s] for s in range(13)]})


def check_world(client: Client) -> None:
    assert wait_until(lambda: phase(client) == "done", 180, 0.2), client.state("conductor")
    world = client.state("sim")["cards"]
    for card, where in expected_places(client.state("conductor")["arrangement"]).items():
        assert world[card] == where


def test_a_killed_conductor_continues_its_round(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config_path = write_config(tmp_path, blind_model(tmp_path / "blind.onnx"), endpoint)
    config = load_config(config_path)
    with ExitStack() as stack:
        client = start_cell(config, endpoint, stack, services=("arm", "camera", "detector", "strategy"))
        conductor = spawn("conductor", config_path)
        try:
            assert wait_until(lambda: client.alive("conductor"), 20)
            dealt = client.call("sim", "deal", {"seed": 21})["dealt"]
            client.call("conductor", "start", {"cards": dealt})
            in_rack = lambda: sum(v["where"] == "rack" for v in client.state("sim")["cards"].values())  # noqa: E731
            assert wait_until(lambda: in_rack() >= 7, 60, 0.01)
            conductor.kill()
            conductor.wait()
            held = in_rack()
            conductor = spawn("conductor", config_path)  # picks the round up from the journal
            assert wait_until(lambda: client.alive("conductor"), 20)
            finish_by_hand(client, dealt)
            check_world(client)
            assert held >= 7 and client.state("conductor")["round"] == 1
        finally:
            conductor.kill()


def modbus_cell(tmp_path: Path, stack: ExitStack, model: Path, arm_in_process: bool, camera: str = ""):
    """The twin with its TM controller emulator and the services, the arm on the Modbus backend
    (in this process, or left for the caller to start as its own process), the camera as the
    config lines ``camera`` say. Returns the client, the config file, the twin and the emulator."""
    from services.core.config import ArmBackend
    from sim.emulator import ControllerEmulator
    from sim.service import SimService
    from sim.twin import Twin

    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    extra = (f'[arm]\nbackend = "modbus"\n[arm.modbus]\nport = {port}\nheartbeat_s = 0.2\n'
             f'[sim]\nemulator_listen = ["127.0.0.1", {port}]\n{camera}')
    config_path = write_config(tmp_path, model, endpoint, extra)
    config = load_config(config_path)
    assert config.arm.backend is ArmBackend.MODBUS
    twin = Twin(config)
    services = ("camera", "detector", "strategy", "conductor") + (("arm",) if arm_in_process else ())
    client = start_cell(config, endpoint, stack, services=())
    stack.callback(twin.close)
    sim = SimService(stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,)))),
                     config, twin)
    stack.callback(sim.close)
    emulator = ControllerEmulator(config, twin, on_change=sim.refresh)
    stack.callback(emulator.close)
    start_services(config, endpoint, stack, services)  # after the emulator: the arm finds its controller
    return client, config_path, twin, emulator


def test_a_full_round_through_the_modbus_backend(tmp_path):
    with ExitStack() as stack:
        client, *_ = modbus_cell(tmp_path, stack, MODEL, arm_in_process=True)
        state = play_round(client, seed=12, timeout_s=600)
        assert state["phase"] == "done", state.get("last_error")
        check_report(json.loads(Path(state["report"]).read_text()), client.state("sim"))


def test_a_full_round_through_the_modbus_backend_with_the_robots_own_camera(tmp_path):
    """camera.backend = "tmvision": every photo of the round is the emulator's, posted over HTTP
    as TMflow's Vision node posts it, published by the camera, and answered with what was read."""
    camera = f'[camera]\nbackend = "tmvision"\n[camera.tmvision]\nport = {free_port()}\n'
    with ExitStack() as stack:
        client, _, _, emulator = modbus_cell(tmp_path, stack, MODEL, arm_in_process=True, camera=camera)
        posted = []
        stack.callback(client.session.declare_subscriber("poker/t1/camera/frame", posted.append).undeclare)
        state = play_round(client, seed=12, timeout_s=600)
        assert state["phase"] == "done", state.get("last_error")
        report = json.loads(Path(state["report"]).read_text())
        check_report(report, client.state("sim"))
        jobs = [name for _, name in emulator.executed].count("VISION_JOB")
        assert jobs >= 2 and wait_until(lambda: len(emulator.vision_replies) == len(posted) == jobs, 30)
        first, final = emulator.vision_replies[0]["annotations"], emulator.vision_replies[-1]["annotations"]
        assert sorted(a["label"] for a in first) == sorted(report["deal"])  # the rack, as the robot's screen shows it
        assert not report["placement_check"]["left_in_rack"]
        assert not [a for a in final if a["label"] in report["deal"] and a["score"] >= 0.5]  # the emptied rack


def test_an_arm_service_that_dies_pauses_the_round_until_it_is_back(tmp_path):
    """Over Modbus, so the twin (with the controller emulator) outlives the arm service."""
    with ExitStack() as stack:
        client, config_path, *_ = modbus_cell(tmp_path, stack, blind_model(tmp_path / "blind.onnx"),
                                              arm_in_process=False)
        arm = spawn("arm", config_path)
        try:
            assert wait_until(lambda: client.alive("arm"), 20)
            dealt = client.call("sim", "deal", {"seed": 5})["dealt"]
            client.call("conductor", "start", {"cards": dealt})
            assert wait_until(lambda: phase(client) == "waiting_for_person", 180, 0.2)
            arm.kill()
            arm.wait()
            client.call("conductor", "confirm", {"read": [dealt[12 - s] for s in range(13)]})
            assert wait_until(lambda: phase(client) == "paused", 30, 0.1)
            assert "arm" in client.state("conductor")["hold"]["reason"]
            arm = spawn("arm", config_path)
            check_world(client)
            timings = client.state("conductor")["timings"]
            assert "robot time could not be read" in timings["arrange"]["robot_s_lost"]
            assert "robot_s_lost" in timings["play"] and "robot_s_lost" not in timings["get_cards"]
        finally:
            arm.kill()


def test_a_round_with_every_service_in_its_own_process(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config_path = write_config(tmp_path, blind_model(tmp_path / "blind.onnx"), endpoint)
    router = subprocess.Popen(["poker-router", "--listen", endpoint], stdout=subprocess.PIPE, text=True)
    router.stdout.readline()
    procs = [spawn(name, config_path) for name in SERVICES]
    try:
        with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))) as session:
            client = Client(session, "poker/t1")
            assert wait_until(lambda: all(client.alive(s) for s in (*SERVICES, "sim")), 30)
            dealt = client.call("sim", "deal", {"seed": 8})["dealt"]
            client.call("conductor", "start", {"cards": dealt})
            assert wait_until(lambda: phase(client) == "getting", 30, 0.05)
            cli = ["zenoh", "--mode", "client", "--connect", endpoint, "--cfg", "scouting/multicast/enabled:false",
                   "--cfg", "queries_default_timeout:3000", "get", "-s", "poker/t1/**", "--decoder", "json"]
            out = subprocess.run(cli, capture_output=True, text=True, timeout=60)
            states = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
            assert any("phase" in s and "round" in s for s in states)  # conductor
            assert any("joints" in s and "robot_time_s" in s for s in states)  # arm
            assert any("cards" in s and isinstance(s["cards"], dict) for s in states)  # sim
            assert any(s.get("strategy") == "optimal" for s in states)  # strategy
            assert any("bands" in s for s in states) and any("backend" in s and "frames" in s for s in states)
            finish_by_hand(client, dealt)
            check_world(client)
    finally:
        for proc in procs + [router]:
            proc.send_signal(signal.SIGINT)
        for proc in procs + [router]:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
