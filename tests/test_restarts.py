"""A restart never repeats nor forgets: an arm killed in the middle of a get-card (on the twin
and on the Modbus cell), a twin that outlives its arm, and an unfinished round on a fresh twin."""
from __future__ import annotations

import json
import subprocess
from contextlib import ExitStack
from pathlib import Path

import pytest

from services.conductor.journal import Journal
from services.conductor.robot import start_cell
from services.core.cards import parse_card
from services.core.config import load_config
from services.core.errors import NoSuchService, RemoteError, Timeout
from services.core.zservice import Client, wait_until
from sim.twin import world_path
from conftest import free_port
from test_conductor import MODEL, blind_model, expected_places, modbus_cell, phase, spawn, write_config

SLOT = 4  # the get-card cut in the middle
ANSWERS = ("poker-robot confirm", "poker-robot resume", "poker-robot abort")


class Processes:
    """Processes a test starts; every one is killed at the end, whatever happened."""

    def __init__(self, stack: ExitStack):
        self.procs: list[subprocess.Popen] = []
        stack.callback(self.kill_all)

    def spawn(self, name: str, config: Path) -> subprocess.Popen:
        proc = spawn(name, config)
        self.procs.append(proc)
        return proc

    def kill_all(self) -> None:
        for proc in self.procs:
            proc.kill()
            proc.wait(timeout=10)


def attached(world: Path) -> str | None:
    """The card on the sucker, from the twin's kept world (written after every change)."""
    try:
        return json.loads(world.read_text())["attached"]
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def answering(client: Client, service: str) -> bool:
    try:
        client.state(service)
        return True
    except NoSuchService:
        return False


def serving(client: Client, service: str, verb: str) -> bool:
    """Whether ``service`` serves ``verb`` yet: a service is alive and shows its state before it
    declares its verbs, and names them all in its reply to one it lacks."""
    try:
        client.call(service, "no-such-verb", timeout=1.0)
    except RemoteError as exc:
        return exc.code == "unknown_command" and verb in exc.message.split("its commands: ")[-1].split(", ")
    except (NoSuchService, Timeout):
        return False
    return False


def restart(procs: Processes, arm: subprocess.Popen, config_path: Path, client: Client) -> None:
    """Kill the arm (with the twin it hosts) and start it again; back once both answer again.
    The killed process's liveliness tokens linger a moment, so they are waited out first."""
    arm.kill()
    arm.wait()
    assert wait_until(lambda: not client.alive("arm") and not client.alive("sim"), 15, 0.05)
    procs.spawn("arm", config_path)
    assert wait_until(lambda: answering(client, "arm") and answering(client, "sim"), 30, 0.1)


def finished(client: Client, dealt: list[str]) -> dict:
    """The report of the round once it is done; the read is given by hand where the detector
    cannot make it (the blind one of these tests: the detector is not what they are about)."""
    def done() -> bool:
        state = client.state("conductor")
        if state["phase"] == "waiting_for_person" and "could not be read" in state["hold"]["reason"]:
            client.call("conductor", "confirm", {"read": [dealt[12 - s] for s in range(13)]})
        return state["phase"] == "done" and "report" in state
    assert wait_until(done, 150, 0.2), client.state("conductor")
    return json.loads(Path(client.state("conductor")["report"]).read_text())


def arm_apart(stack: ExitStack, config_path: Path, endpoint: str, seed: int):
    """The cell in this process but the arm, which hosts the twin in a process of its own; a round
    on a seeded deal started. Returns (config, processes, client, the arm's process, the deal)."""
    config = load_config(config_path)
    procs = Processes(stack)
    client = start_cell(config, endpoint, stack, services=("camera", "detector", "strategy", "conductor"))
    arm = procs.spawn("arm", config_path)
    assert wait_until(lambda: serving(client, "arm", "get_card") and serving(client, "sim", "deal"), 30, 0.1)
    dealt = client.call("sim", "deal", {"seed": seed})["dealt"]
    client.call("conductor", "start", {"cards": dealt})
    return config, procs, client, arm, dealt


def restart_arm_and_finish(procs: Processes, arm, config_path: Path, config, client: Client, dealt: list[str],
                           step: str) -> dict:
    """Kill the arm, start it again and let the round finish: every card placed and picked exactly
    twice (box or table, rack), the cut ``step`` settled by the twin's world. Returns the report."""
    restart(procs, arm, config_path, client)
    report = finished(client, dealt)
    world = client.state("sim")
    assert report["every_card_placed"] and report["final"] == world["cards"]
    assert world["picks"] == {c: 2 for c in dealt}  # no skill ran twice
    settled = Journal(config.conductor.journal).step(1, step)["detail"]
    assert "twin's world" in settled.get("settled", "") or settled.get("done", "").startswith("carry"), settled
    return report


def test_an_arm_killed_mid_get_card_on_the_twin_is_settled_by_the_twins_world(tmp_path):
    """The arm hosts the twin: killed with a card on its sucker, the restarted arm finds the twin's
    world where it was, refuses to run the cut op again, and the conductor, seeing the card on the
    sucker, has it carried on into its slot. Every card is picked exactly twice (box, rack)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config_path = write_config(tmp_path, blind_model(tmp_path / "blind.onnx"), endpoint, "[sim]\ntime_scale = 0.05\n")
    with ExitStack() as stack:
        config, procs, client, arm, dealt = arm_apart(stack, config_path, endpoint, 31)
        card = dealt[12 - SLOT]
        assert wait_until(lambda: attached(world_path(config)) == card, 120, 0.002)
        restart_arm_and_finish(procs, arm, config_path, config, client, dealt, f"get {SLOT}")


def test_an_arm_killed_mid_get_card_on_the_modbus_cell_asks_a_person(tmp_path):
    """Over Modbus nothing tells where the card is: the restarted arm refuses the cut op, the
    conductor holds with the reason and the commands; no command ran twice, no card moved
    meanwhile; once a person puts the card in its slot and confirms, the round ends well."""
    with ExitStack() as stack:
        procs = Processes(stack)
        client, config_path, twin, emulator = modbus_cell(tmp_path, stack, blind_model(tmp_path / "blind.onnx"),
                                                          arm_in_process=False)
        arm = procs.spawn("arm", config_path)
        assert wait_until(lambda: client.alive("arm"), 30)
        dealt = client.call("sim", "deal", {"seed": 33})["dealt"]
        client.call("conductor", "start", {"cards": dealt})
        card = parse_card(dealt[12 - SLOT])
        assert wait_until(lambda: twin.attached == card, 120, 0.001)
        arm.kill()
        arm.wait()
        procs.spawn("arm", config_path)
        # first the card is unknown while no arm answers (card_unknown); then the restarted arm refuses the cut op
        def held_for_the_cut() -> bool:  # one state read: the card_unknown hold may clear between two
            state = client.state("conductor")
            return state["phase"] == "waiting_for_person" and "cut in the middle" in (state["hold"] or {}).get("reason", "")

        assert wait_until(held_for_the_cut, 60, 0.1), client.state("conductor")
        reason = client.state("conductor")["hold"]["reason"]
        assert f"get {SLOT}" in reason and "cut in the middle" in reason and all(a in reason for a in ANSWERS), reason
        seqs = [seq for seq, _ in emulator.executed]
        assert len(seqs) == len(set(seqs))
        cards = twin.state()["cards"]
        assert twin.picks == {str(c): 1 for c in dealt[12 - SLOT:]}
        assert all(cards[dealt[12 - s]] == {"where": "rack", "slot": s} for s in range(SLOT))
        assert all(cards[dealt[12 - s]]["where"] == "box" for s in range(SLOT + 1, 13))
        twin.hand(card, SLOT)  # the person's hand
        client.call("conductor", "confirm", {})
        report = finished(client, dealt)
        assert report["every_card_placed"], report["placement_check"]
        assert twin.picks == {c: 2 for c in dealt}
        seqs = [seq for seq, _ in emulator.executed]
        assert len(seqs) == len(set(seqs))


def test_a_restarted_arm_keeps_the_twins_world(tmp_path):
    """The world outlives the arm process that hosts the twin: cards, arm and sucker."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config_path = write_config(tmp_path, MODEL, endpoint)
    config = load_config(config_path)
    with ExitStack() as stack:
        procs = Processes(stack)
        client = start_cell(config, endpoint, stack, services=())
        arm = procs.spawn("arm", config_path)
        assert wait_until(lambda: serving(client, "arm", "get_card") and serving(client, "sim", "deal"), 30, 0.1)
        client.call("sim", "deal", {"seed": 5})
        for slot in range(3):
            client.call("arm", "get_card", {"slot": slot}, timeout=60)
        before, joints = client.state("sim"), client.state("arm")["joints"]
        restart(procs, arm, config_path, client)
        assert client.state("sim") == before and client.state("arm")["joints"] == joints


def test_an_unfinished_round_on_a_fresh_twin_is_stale_until_abandoned(tmp_path):
    """The journal holds an unfinished round whose twin is gone (its world file removed, as on a
    fresh twin): the conductor does not play it on, says why and how to abandon it; a start is
    refused with the same choice; after `poker-robot abandon`, a new round plays."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config_path = write_config(tmp_path, blind_model(tmp_path / "blind.onnx"), endpoint)
    config = load_config(config_path)
    journal = Journal(config.conductor.journal)
    rid = journal.new_round({"seed": 3, "cards": None, "token": "old"})
    journal.start_step(rid, "deal", {})
    journal.finish_step(rid, "deal", {"dealt": ["AS", "KS", "QS", "JS", "10S", "9S", "8S", "7S", "6S", "5S", "4S",
                                                "3S", "2S"]}, [])
    journal.set_fact(rid, "deal", ["AS", "KS", "QS", "JS", "10S", "9S", "8S", "7S", "6S", "5S", "4S", "3S", "2S"])
    journal.close()
    with ExitStack() as stack:
        client = start_cell(config, endpoint, stack, services=("arm", "camera", "detector", "strategy", "conductor"))
        assert wait_until(lambda: phase(client) == "stale", 60, 0.1), client.state("conductor")
        reason = client.state("conductor")["hold"]["reason"]
        assert "world is gone" in reason and "fresh twin" in reason and "poker-robot abandon" in reason
        with pytest.raises(RemoteError) as err:
            client.call("conductor", "start", {"seed": 8})
        assert err.value.code == "not_ready" and "poker-robot abandon" in err.value.message
        done = subprocess.run(["poker-robot", "abandon", "--config", str(config_path), "--connect", endpoint],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0 and f"round {rid} abandoned" in done.stdout, (done.stdout, done.stderr)
        assert wait_until(lambda: phase(client) == "aborted", 30, 0.1)
        dealt = client.call("sim", "deal", {"seed": 8})["dealt"]
        client.call("conductor", "start", {"cards": dealt})
        report = finished(client, dealt)
        assert report["every_card_placed"] and report["round"] == rid + 1
        assert set(report["final"]) == set(expected_places(report["arrangement"]))


def test_the_arms_record_of_its_ops_outlives_the_arm(tmp_path):
    """An arm started again (a new record on the same file) answers a finished op without moving,
    refuses an op cut in the middle as ``interrupted``, and carries nothing off an empty sucker."""
    from dataclasses import replace

    from services.arm.backend import make_backend
    from services.arm.controller import ArmController
    from services.arm.ops import OpsRecord, ops_path
    from services.core.config import CellConfig
    from services.core.errors import Interrupted, NotReady
    from sim.twin import Twin

    base = CellConfig()
    config = replace(base, conductor=replace(base.conductor, journal=str(tmp_path / "journal.sqlite")))
    twin = Twin(config)
    try:
        dealt = twin.deal(seed=2)
        first = OpsRecord(ops_path(config))
        ArmController(config, make_backend(config, twin), ops=first).get_card(0, op="round1.x:get 0")
        first.start("round1.x:get 1", "get_card 1")  # the process dies here
        first.close()
        again = ArmController(config, make_backend(config, twin), ops=OpsRecord(ops_path(config)))
        assert again.get_card(0, op="round1.x:get 0")["repeated"] and twin.picks == {str(dealt[12]): 1}
        with pytest.raises(Interrupted, match="get_card 1 .* cut in the middle by a restart"):
            again.get_card(1, op="round1.x:get 1")
        with pytest.raises(NotReady, match="the sucker holds no card"):
            again.carry(1, None, None, op="round1.x:get 1 carry 1")
        assert twin.picks == {str(dealt[12]): 1} and twin.state()["cards"][str(dealt[11])]["where"] == "box"
    finally:
        twin.close()


def test_an_op_asked_again_while_it_runs_is_not_taken_for_a_cut_one(tmp_path):
    """A conductor started again asks for the op its predecessor sent: while the arm still runs it,
    the answer is not_ready (ask again), then the op's reply, and the card moves once."""
    import threading
    from dataclasses import replace

    from services.arm.backend import make_backend
    from services.arm.controller import ArmController
    from services.core.config import CellConfig
    from services.core.errors import NotReady
    from sim.twin import Twin

    base = CellConfig()
    config = replace(base, sim=replace(base.sim, time_scale=0.1))
    twin = Twin(config)
    try:
        dealt = twin.deal(seed=6)
        arm = ArmController(config, make_backend(config, twin))
        first = threading.Thread(target=arm.get_card, args=(0, None, "round1.y:get 0"))
        first.start()
        assert wait_until(lambda: arm.ops.get("round1.y:get 0") is not None, 10, 0.001)
        with pytest.raises(NotReady, match="is running"):
            arm.get_card(0, op="round1.y:get 0")
        first.join(30)
        assert arm.get_card(0, op="round1.y:get 0")["repeated"] and twin.picks == {str(dealt[12]): 1}
    finally:
        twin.close()
