"""``poker-robot up`` supervises its processes: SIGTERM stops every child, a port in use stops it
before anything starts, a child that dies is started again and the round goes on, a waiting
round says at once how to answer it."""
from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from services.core.config import ZenohConfig, ZenohMode
from services.core.zservice import Client, open_session, wait_until
from conftest import ROOT, free_port
from test_conductor import MODEL, blind_model, write_config


class Robot:
    """``poker-robot COMMAND`` as a user runs it; its output read line by line, on a thread."""

    def __init__(self, command: str, *args: str):
        self.proc = subprocess.Popen(["poker-robot", command, *args], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            self._new.put(line)

    def wait_for(self, pattern: str, timeout: float = 120.0) -> re.Match:
        """The first line (seen so far or to come) matching ``pattern``."""
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            for line in self.lines[seen:]:
                found = re.search(pattern, line)
                if found:
                    return found
            seen = len(self.lines)
            try:
                self._new.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None and seen == len(self.lines):
                    break
        raise AssertionError(f"no line matching {pattern!r}; output:\n" + "\n".join(self.lines[-40:]))

    def pids(self) -> dict[str, int]:
        """The newest pid of each child, as ``up`` said it."""
        return {m[0]: int(m[1]) for m in re.findall(r"started poker-(\w+) \(pid (\d+)\)", "\n".join(self.lines))}

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        for pid in self.pids().values():
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


@pytest.fixture
def up_cell(tmp_path):
    """A config of a cell of its own (router and page on free ports), and ``up`` runs of it that are
    stopped, with every child, whatever the test does."""
    runs: list[Robot] = []

    def start(model: Path = MODEL, *args: str, command: str = "up") -> tuple[Robot, str, Path]:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        config = write_config(tmp_path, model, endpoint, f"[view]\nport = {free_port()}\n")
        runs.append(Robot(command, "--config", str(config), "--listen", endpoint, *args))
        return runs[-1], endpoint, config

    yield start
    for run in runs:
        run.stop()


@pytest.mark.parametrize("play", [False, True])
def test_sigterm_to_up_stops_every_child(up_cell, tmp_path, play):
    """Idle, and with a round under way (it waits for a person: the photos cannot be read)."""
    up, _, _ = up_cell(blind_model(tmp_path / "blind.onnx"), *(["--play"] if play else []))
    up.wait_for("all services running")
    if play:
        up.wait_for(r"round 1: waiting_for_person")
    pids = up.pids()
    assert set(pids) == {"router", "arm", "camera", "detector", "strategy", "conductor", "view"}
    up.proc.send_signal(signal.SIGTERM)
    assert up.proc.wait(timeout=60) == (130 if play else 0)
    if play:
        up.wait_for("the round stays unfinished in the journal")
    assert wait_until(lambda: not any(alive(pid) for pid in pids.values()), 20), \
        {name: pid for name, pid in pids.items() if alive(pid)}


def test_a_port_in_use_stops_up_before_any_service_starts(up_cell, tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = write_config(tmp_path, MODEL, f"tcp/127.0.0.1:{port}")
        done = subprocess.run(["poker-robot", "up", "--config", str(config), "--listen", f"tcp/127.0.0.1:{port}"],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and f"port {port} on 127.0.0.1 (the router) is in use" in done.stderr, done.stderr
    assert "started" not in done.stdout


def test_up_restarts_a_dead_conductor_and_router_and_the_round_goes_on(up_cell, tmp_path):
    """No seed given: up picks one and says it. The conductor killed while it gets the cards and
    the router killed while the round waits for a person are started again; the waiting round
    said why and how to answer, and the answer, given with poker-robot confirm, ends it well."""
    up, endpoint, config = up_cell(blind_model(tmp_path / "blind.onnx"), "--play")
    seed = int(up.wait_for(r"^seed (\d+) \(picked at random")[1])
    up.wait_for("all services running")
    up.wait_for(r"round 1: getting")
    conductor = up.pids()["conductor"]
    os.kill(conductor, signal.SIGKILL)
    up.wait_for(rf"poker-conductor \(pid {conductor}\) died with exit code -9; starting it again")
    up.wait_for(r"round 1: waiting_for_person \(the cards could not be read")
    up.wait_for(rf"answer: poker-robot confirm --connect {re.escape(endpoint)}")
    router = up.pids()["router"]
    os.kill(router, signal.SIGKILL)
    up.wait_for(rf"poker-router \(pid {router}\) died with exit code -9; starting it again")
    up.wait_for(r"poker-router listening again")
    with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))) as session:
        client = Client(session, "poker/t1")
        assert wait_until(lambda: client.alive("sim") and client.alive("conductor"), 30)
        cards = client.state("sim")["cards"]
    by_slot = sorted((where["slot"], card) for card, where in cards.items() if where["where"] == "rack")
    assert len(by_slot) == 13 and seed >= 0
    done = subprocess.run(["poker-robot", "confirm", "--config", str(config), "--connect", endpoint,
                           "--read", *[card for _, card in by_slot]], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert up.proc.wait(timeout=240) == 0, "\n".join(up.lines[-30:])
    up.wait_for(r"every card in its place: True")


def test_play_says_its_seed_and_at_once_how_to_answer_a_waiting_round(up_cell, tmp_path):
    """`poker-robot play` without --seed says the seed it picked; its round, which cannot read the
    photos, says at once that it waits, why, and the commands that answer; one of them ends it."""
    play, endpoint, config = up_cell(blind_model(tmp_path / "blind.onnx"), "--out", str(tmp_path / "out"),
                                     command="play")
    play.wait_for(r"^seed \d+ \(picked at random; --seed \d+ deals the same cards again\)")
    play.wait_for(r"round 1: waiting_for_person \(the cards could not be read after 1 photos")
    play.wait_for(rf"answer: poker-robot confirm --connect {re.escape(endpoint)} \[--read C1 ... C13\] \| "
                  rf"poker-robot resume --connect {re.escape(endpoint)} \| poker-robot abort")
    done = subprocess.run(["poker-robot", "abort", "--config", str(config), "--connect", endpoint], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and 'abort: {"aborting": true}' in done.stdout, done.stderr
    assert play.proc.wait(timeout=60) == 1
    play.wait_for("round ended aborted")


def test_the_cameras_tmvision_port_in_use_is_named_before_anything_starts():
    from dataclasses import replace

    from services.conductor.supervise import Supervisor, check_free
    from services.core.config import CameraBackend, CellConfig, TmVisionConfig
    from services.core.errors import PokerError

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = CellConfig()
        config = replace(config, camera=replace(config.camera, backend=CameraBackend.TMVISION,
                                                tmvision=TmVisionConfig(port=port)))
        supervisor = Supervisor(config, None, "tcp/127.0.0.1:0", ("camera",))
        with pytest.raises(PokerError, match=f"port {port} on 127.0.0.1 \\(the camera's TMvision server\\) is in use"):
            check_free(supervisor.ports())
