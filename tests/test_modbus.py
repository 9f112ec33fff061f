"""The Modbus backend against the TM controller emulator: a real Modbus/TCP server on 127.0.0.1
serving the TM register map and the mailbox program on the twin."""
from __future__ import annotations

import re
import socket
import threading
from dataclasses import replace

import pytest
from pymodbus.client import ModbusTcpClient

from services.arm import tm_map as tm
from services.arm.backend import make_backend
from services.arm.controller import ArmController
from services.core.poses import matrix_to_pose
from services.core.config import load_config
from services.core.errors import Fault, TransportError
from services.core.zservice import wait_until
from conftest import ROOT, free_port


@pytest.fixture
def cell():
    from sim.emulator import ControllerEmulator
    from sim.twin import Twin

    port = free_port()
    config = load_config(ROOT / "configs/sim-modbus.toml")
    config = replace(config, arm=replace(config.arm, modbus=replace(config.arm.modbus, port=port, move_timeout_s=20)),
                     sim=replace(config.sim, emulator_listen=("127.0.0.1", port)))
    twin = Twin(config)
    emulator = ControllerEmulator(config, twin)
    backend = make_backend(config)
    assert wait_until(lambda: backend.read().connected, 5)
    yield config, twin, emulator, backend, ArmController(config, backend)
    backend.close()
    emulator.close()
    twin.close()


def test_a_round_of_card_moves_through_modbus(cell):
    config, twin, emulator, backend, arm = cell
    dealt = twin.deal(seed=9)
    for slot in range(13):
        assert arm.get_card(slot)["events"][0] == "picked"
    assert {twin.state()["cards"][str(dealt[12 - s])]["slot"] for s in range(13)} == set(range(13))
    arm.photo_pose()
    slot, expected = 0, {}
    for place, n in (("front", 3), ("middle", 5), ("back", 5)):
        for index in range(n):
            arm.play_card(slot, place, index)
            expected[str(dealt[12 - slot])] = {"where": "play", "place": place, "index": index}
            slot += 1
    assert twin.state()["cards"] == expected
    seqs = [seq for seq, _ in emulator.executed]
    assert len(seqs) == len(set(seqs))  # no command ran twice
    assert backend.read().robot_time_s > 60


def test_a_raw_modbus_client_reads_the_twins_pose(cell):
    config, twin, emulator, backend, arm = cell
    arm.photo_pose()
    with ModbusTcpClient("127.0.0.1", port=config.arm.modbus.port) as raw:
        regs = raw.read_input_registers(tm.TCP_POSE, count=12, device_id=1).registers
        flange = tm.registers_to_floats(regs)
        tool = tm.registers_to_floats(raw.read_input_registers(tm.TCP_POSE_TOOL, count=12, device_id=1).registers)
    from services.arm.kinematics import forward

    assert flange == pytest.approx(matrix_to_pose(forward(twin.joints)).tolist(), abs=1e-3)
    assert tool[:3] == pytest.approx(list(config.cell.photo_pose[:3]), abs=1e-2)


def test_a_dropped_connection_mid_move_finishes_without_repeating(cell):
    config, twin, emulator, backend, arm = cell
    twin.deal(seed=4)
    far = [400.0, 300.0, 400.0, 180.0, 0.0, 45.0]
    arm.move_pose([300.0, -200.0, 300.0, 180.0, 0.0, 0.0])
    before = len(emulator.executed)
    emulator.scale = 0.5  # a move of about a second of wall time, so the drop lands in it
    dropper = threading.Thread(target=lambda: wait_until(lambda: len(emulator.executed) > before, 10, 0.005)
                               and emulator.drop_connections(refuse_s=0.6))
    dropper.start()
    arm.move_pose(far)
    dropper.join()
    assert [code for _, code in emulator.executed[before:]] == ["MOVE_PTP_POSE"]  # exactly once
    drop = emulator.drops[-1]  # where the move was when the link went down
    assert drop is not None and drop["seq"] == emulator.executed[before][0] and 0 <= drop["done"] < 1
    assert backend.read().pose[:3] == pytest.approx(far[:3], abs=0.05)
    assert backend.read().connected


def test_emergency_stop_during_a_move_faults_until_cleared(cell):
    config, twin, emulator, backend, arm = cell
    arm.move_pose([300.0, -200.0, 300.0, 180.0, 0.0, 0.0])
    emulator.scale = 0.5
    threading.Timer(0.15, lambda: emulator.set_estop(True)).start()
    with pytest.raises(Fault):
        arm.move_pose([400.0, 300.0, 400.0, 180.0, 0.0, 45.0])
    assert wait_until(lambda: "emergency stop" in (backend.read().fault or ""), 3)
    assert "emergency stop" in arm.state()["fault"]
    moved_before = len(emulator.executed)
    with pytest.raises(Fault, match="emergency stop"):
        arm.move_pose([350.0, 0.0, 350.0, 180.0, 0.0, 0.0])
    assert len(emulator.executed) == moved_before  # nothing was sent
    with pytest.raises(Fault, match="cannot clear: emergency stop"):
        arm.clear_fault()
    emulator.set_estop(False)
    emulator.scale = 0.01
    arm.clear_fault()
    assert arm.move_pose([350.0, 0.0, 350.0, 180.0, 0.0, 0.0])["done"] == "move"


def test_stalled_robot_heartbeat_is_a_fault(cell):
    config, twin, emulator, backend, arm = cell
    emulator.stall_heartbeat(True)
    assert wait_until(lambda: "heartbeat" in (backend.read().fault or ""), 5)


def test_unmapped_registers_and_malformed_replies_give_clear_errors(cell):
    from services.arm.modbus import DeviceError, ModbusBackend

    config, twin, emulator, backend, arm = cell
    with pytest.raises(DeviceError, match="unmapped address"):
        backend.read_input_registers(5000, 2)
    # a device that answers garbage
    junk = socket.socket()
    junk.bind(("127.0.0.1", 0))
    junk.listen()
    port = junk.getsockname()[1]

    def answer_garbage():
        conn, _ = junk.accept()
        while conn.recv(256):
            conn.sendall(b"\x00\x01garbage that is no modbus frame")
    threading.Thread(target=answer_garbage, daemon=True).start()
    bad = ModbusBackend(replace(config, arm=replace(config.arm, modbus=replace(config.arm.modbus, port=port,
                                                                                timeout_s=0.5, reconnect_max_s=0.3))))
    try:
        with pytest.raises(TransportError) as err:
            bad.read_input_registers(tm.TCP_POSE, 12)
        assert re.match(r"read (holding|input) \d+\+\d+: ", str(err.value)), str(err.value)  # names the request
        assert not bad.read().connected
    finally:
        bad.close()
        junk.close()


def test_a_render_during_a_move_does_not_fault_a_healthy_robot(cell):
    """The twin's lock is held (as a render holds it) for more than four heartbeats while the
    emulator moves the arm: heartbeats must go on, and the move end well."""
    config, twin, emulator, backend, arm = cell
    emulator.scale = 0.5
    before = len(emulator.executed)
    moved = []
    mover = threading.Thread(target=lambda: moved.append(arm.move_pose([400.0, 300.0, 400.0, 180.0, 0.0, 45.0])))
    mover.start()
    assert wait_until(lambda: len(emulator.executed) > before, 10, 0.005)
    beats = []
    with twin.lock, ModbusTcpClient("127.0.0.1", port=config.arm.modbus.port, timeout=0.5, retries=0) as raw:
        for _ in range(3):  # the robot's heartbeat, read straight from the controller during the "render"
            beats.append(raw.read_holding_registers(tm.MB_ROBOT_HEARTBEAT, count=1, device_id=1).registers[0])
            threading.Event().wait(2 * config.arm.modbus.heartbeat_s)
    mover.join(30)
    assert len(set(beats)) == 3
    assert moved and moved[0]["done"] == "move"
    assert backend.read().fault is None and backend.read().connected


INJECTED = {
    "heartbeat": (lambda e: e.stall_heartbeat(True), "mailbox heartbeat stopped"),
    "robot error": (lambda e: e.set_robot_error(0x1234ABCD), "robot error, code 0x1234abcd"),
    "project stopped": (lambda e: e.set_project_running(False), "TMflow project is not running"),
    "refused": (lambda e: e.refuse_requests(True), "the controller refused the heartbeat"),
}


@pytest.mark.parametrize("fault", list(INJECTED))
def test_a_fault_between_commands_shows_in_the_arm_state(cell, sessions, fault):
    """No command runs: the heartbeat alone finds the fault, and the arm's Zenoh state shows it."""
    from services.arm.service import ArmService
    from services.core.zservice import Client

    config, twin, emulator, backend, arm = cell
    service = ArmService(sessions(), config)
    client = Client(sessions(), config.prefix)
    try:
        assert wait_until(lambda: client.alive("arm") and client.state("arm")["connected"], 10)
        assert client.state("arm")["fault"] is None
        inject, words = INJECTED[fault]
        inject(emulator)
        assert wait_until(lambda: words in (client.state("arm")["fault"] or ""), 10), client.state("arm")
    finally:
        service.close()


def test_a_controller_that_refuses_during_a_move_is_an_error_at_once(cell):
    """A refusal is no lost link: the command ends with the device's error, not a retry until the
    move's timeout, and the heartbeat puts the arm in fault."""
    from services.arm.modbus import DeviceError

    config, twin, emulator, backend, arm = cell
    emulator.scale = 0.5
    before = len(emulator.executed)
    threading.Thread(target=lambda: wait_until(lambda: len(emulator.executed) > before, 10, 0.005)
                     and emulator.refuse_requests(True)).start()
    with pytest.raises(DeviceError) as err:
        arm.move_pose([400.0, 300.0, 400.0, 180.0, 0.0, 45.0])
    assert "device failure" in str(err.value)
    assert wait_until(lambda: "refused the heartbeat" in (backend.read().fault or ""), 5)
    emulator.refuse_requests(False)
    arm.clear_fault()
    assert backend.read().fault is None
