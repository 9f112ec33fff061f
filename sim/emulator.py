"""An emulator of the TM5-900 controller for the Modbus backend: a real Modbus/TCP server
(pymodbus) exposing the TM register map, and the mailbox program of docs/tmflow-mailbox.md
running against the twin, as the TMflow project does on a real robot.

Moves take the twin's robot time scaled by ``sim.emulator_time_scale``; the pose and joint
registers follow the twin during the move. The vision job does what TMflow's Vision node does:
it photographs the twin from the arm's eye-in-hand camera, posts the JPEG over HTTP to the
external-detection URL (the camera's TMvision server of the cell config; multipart form file
``file``, ``model_id`` in the query) and waits for the server's answer. Faults can be injected
for tests: e-stop, a robot error code, dropped connections (each drop is recorded with how far
the move then was), a stalled robot heartbeat, the project stopped, a controller that answers
every request with a Modbus exception, a Vision node that posts nothing.

The twin is called on a worker thread, never on the event loop: the twin's lock is also taken by
its renders (~0.5 s), and a blocked loop would stop the heartbeats and fault a healthy robot.
"""
from __future__ import annotations

import asyncio
import http.client
import json
import logging
import threading
import time
import urllib.request
import uuid
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import cv2
import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.server import ModbusTcpServer

from services.arm import tm_map as tm
from services.arm.kinematics import Tool, forward, inverse
from services.core.poses import matrix_to_pose
from services.arm.trajectory import interpolate, joint_move_time
from services.core.config import CellConfig

logging.getLogger("pymodbus").setLevel(logging.WARNING)  # its debug log traces every frame
log = logging.getLogger("poker.emulator")
TICK_S = 0.01
BIT_FCS = (1, 2, 5, 15)
VISION_POST_TIMEOUT_S = 30.0  # the Vision node waits this long for the external-detection server's answer


class _Stopped(Exception):
    def __init__(self, code: tm.MailboxError):
        self.code = code


class ControllerEmulator:
    def __init__(self, config: CellConfig, twin, on_change: Callable[[], None] = lambda: None,
                 address: tuple[str, int] | None = None):
        self.config = config
        self.twin = twin
        self.on_change = on_change
        self.address = tuple(address or config.sim.emulator_listen)
        self.scale = config.sim.emulator_time_scale
        self.tool = Tool(config.cell.tool)
        self.holding = {a: 0 for a in range(9000, 10000)}
        self.bits = {"di": {tm.DI_LINK: True, tm.DI_RUNNING: True, tm.DI_GET_CONTROL: True}, "coil": {}}
        self.robot_error = 0
        self.heartbeat_stalled = False
        self.motion_s = 0.0
        self.refusing = False
        self.executed: list[tuple[int, str]] = []  # (seq, command) of every command run, in order
        self.drops: list[dict | None] = []  # per connection drop: the move then running, or None
        server = config.camera.tmvision  # what TMflow's Vision node is set to post to
        self.vision_url = f"http://{server.host}:{server.port}/api/DET?model_id=cards"
        self.vision_posting = True
        self.vision_replies: list[dict] = []  # the server's answer to each photo posted, as TMflow shows it
        self._motion: dict | None = None  # {"seq", "done": share of the move's steps}
        self._twin_worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tm-emulator-twin")
        self._vision_worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tm-emulator-vision")
        self._pc_beat = (0, time.monotonic())
        self._busy = False
        self._latched = False  # an error stops the program's motion until CLEAR_FAULT
        self._loop = asyncio.new_event_loop()
        self._server: ModbusTcpServer | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run_loop, name="tm-emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError(f"the TM emulator did not start on {self.address}")

    # --- fault injection --------------------------------------------------------------------
    def set_estop(self, pressed: bool) -> None:
        self.bits["di"][tm.DI_ESTOP] = pressed

    def set_robot_error(self, code: int) -> None:
        self.robot_error = code
        self.bits["di"][tm.DI_ERROR] = bool(code)

    def set_project_running(self, running: bool) -> None:
        self.bits["di"][tm.DI_RUNNING] = running

    def stall_heartbeat(self, stalled: bool) -> None:
        self.heartbeat_stalled = stalled

    def refuse_requests(self, refusing: bool) -> None:
        """Answer every Modbus request with the exception 'device failure'."""
        self.refusing = refusing

    def set_vision_posting(self, posting: bool) -> None:
        """Off: the vision job runs and ends well, but posts nothing (a Vision node without
        external detection)."""
        self.vision_posting = posting

    def drop_connections(self, refuse_s: float = 0.0) -> None:
        """Close every client connection; with ``refuse_s`` also stop listening that long."""
        asyncio.run_coroutine_threadsafe(self._drop(refuse_s), self._loop).result(10 + refuse_s)

    # --- the server ---------------------------------------------------------------------------
    def _device(self) -> SimDevice:
        coils = [SimData(0, count=16, values=False, datatype=DataType.BITS),
                 SimData(tm.END_DO0, count=4, values=False, datatype=DataType.BITS),
                 SimData(tm.COIL_PLAY, count=6, values=False, datatype=DataType.BITS)]
        inputs = [SimData(0, count=16, values=False, datatype=DataType.BITS),
                  SimData(tm.DI_LINK, count=17, values=False, datatype=DataType.BITS)]
        holding = [SimData(9000, count=1000, values=0, datatype=DataType.REGISTERS)]
        registers = [SimData(tm.TCP_POSE, count=60, values=0, datatype=DataType.REGISTERS),
                     SimData(7101, count=2, values=0, datatype=DataType.REGISTERS),
                     SimData(tm.ROBOT_STATE, count=2, values=0, datatype=DataType.REGISTERS),
                     SimData(tm.LAST_ERROR, count=8, values=0, datatype=DataType.REGISTERS)]
        return SimDevice(0, simdata=(coils, inputs, holding, registers), action=self._access)

    async def _access(self, fc, start, address, count, registers, set_values):
        """Every request passes here: the emulator's own model is the truth."""
        if self.refusing:
            return ExcCodes.DEVICE_FAILURE
        if fc in BIT_FCS:
            store = self.bits["di" if fc == 2 else "coil"]
            if set_values is not None:
                for i, v in enumerate(set_values):
                    store[address + i] = bool(v)
                    await self._coil_written(address + i, bool(v))
                return None
            for k in range(len(registers)):
                base = (start + k) * 16
                registers[k] = sum(1 << b for b in range(16) if store.get(base + b, False))
            return None
        if fc in (3, 6, 16, 23):
            if set_values is not None:
                for i, v in enumerate(set_values):
                    self.holding[address + i] = int(v)
                    if address + i == tm.MB_PC_HEARTBEAT:
                        self._pc_beat = (int(v), time.monotonic())
                return None
            for i in range(count):
                registers[address - start + i] = self.holding[address + i]
            return None
        values = self._input_registers()
        for i in range(count):
            registers[address - start + i] = values.get(address + i, 0)
        return None

    def _input_registers(self) -> dict[int, int]:
        joints = self.twin.joints.copy()
        flange = matrix_to_pose(forward(joints))
        tcp = matrix_to_pose(forward(joints) @ self.tool.matrix)
        out = {}
        for base, values in ((tm.TCP_POSE, flange), (tm.JOINTS, joints), (tm.TCP_POSE_TOOL, tcp),
                             (7037, flange), (7049, tcp)):
            for i, reg in enumerate(tm.floats_to_registers([float(v) for v in values])):
                out[base + i] = reg
        out[7101] = 100
        out[7102] = 1
        out[tm.ROBOT_STATE] = 2 if self.robot_error else (4 if self.bits["di"].get(tm.DI_ESTOP) else 0)
        out[tm.OPERATION_MODE] = 1
        out[tm.LAST_ERROR] = (self.robot_error >> 16) & 0xFFFF
        out[tm.LAST_ERROR + 1] = self.robot_error & 0xFFFF
        return out

    async def _coil_written(self, address: int, value: bool) -> None:
        if value and address in (tm.COIL_STOP, tm.COIL_PAUSE):
            self._stop_requested = True
        if address == tm.END_DO0:
            await self._on_twin(self.twin.grip, value)

    async def _on_twin(self, call: Callable, *args):
        return await self._loop.run_in_executor(self._twin_worker, call, *args)

    async def _serve(self) -> None:
        self._server = ModbusTcpServer(self._device(), address=self.address)
        await self._server.serve_forever(background=True)

    async def _drop(self, refuse_s: float) -> None:
        self.drops.append(dict(self._motion) if self._motion else None)
        server = self._server
        if refuse_s > 0:
            await server.shutdown()
            await asyncio.sleep(refuse_s)
            await self._serve()
            return
        for connection in list(server.active_connections.values()):
            connection.close()

    def _run_loop(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop_requested = False
        self._loop.run_until_complete(self._serve())
        self._program_task = self._loop.create_task(self._program())
        self._ready.set()
        self._loop.run_forever()

    # --- the mailbox program (what the TMflow project does) -------------------------------------
    def _faulted(self) -> tm.MailboxError | None:
        di = self.bits["di"]
        if di.get(tm.DI_ESTOP) or self.robot_error or not di.get(tm.DI_RUNNING):
            return tm.MailboxError.STOPPED
        return None

    async def _program(self) -> None:
        beat = 0
        while True:
            if not self.heartbeat_stalled:
                beat = (beat + 1) & 0xFFFF
                self.holding[tm.MB_ROBOT_HEARTBEAT] = beat
            seq = self.holding[tm.MB_SEQ]
            if seq != self.holding[tm.MB_ACK] and not self._busy and not self.heartbeat_stalled:
                self.holding[tm.MB_ACK] = seq
                self._busy = True
                self.holding[tm.MB_STATUS] = tm.Status.BUSY
                self._loop.create_task(self._execute(seq))
            await asyncio.sleep(TICK_S)

    async def _execute(self, seq: int) -> None:
        h = self.holding
        body = [h[a] for a in range(tm.MB_CODE, tm.MB_CHECKSUM)]
        try:
            if tm.checksum(seq, body) != h[tm.MB_CHECKSUM]:
                raise _Stopped(tm.MailboxError.BAD_CHECKSUM)
            try:
                code = tm.Command(h[tm.MB_CODE])
            except ValueError:
                raise _Stopped(tm.MailboxError.UNKNOWN_COMMAND) from None
            if code is tm.Command.CLEAR_FAULT:
                if self._faulted():
                    raise _Stopped(tm.MailboxError.STOPPED)
                self._latched = False
            elif self._latched:
                raise _Stopped(tm.MailboxError.NOT_CLEARED)
            elif self._faulted():
                raise _Stopped(self._faulted())
            target = tm.registers_to_floats([h[a] for a in range(tm.MB_TARGET, tm.MB_TARGET + 12)])
            self.executed.append((seq, code.name))
            if code is tm.Command.GRIP:
                await self._grip(bool(h[tm.MB_PARAM]))
            elif code is tm.Command.VISION_JOB:
                await self._vision_job()
            elif code in (tm.Command.MOVE_PTP_POSE, tm.Command.MOVE_LINE_POSE, tm.Command.MOVE_PTP_JOINTS):
                await self._move(seq, code, target, max(1, h[tm.MB_SPEED]), min(100, h[tm.MB_BLEND]))
            h[tm.MB_ERROR] = tm.MailboxError.NONE
            h[tm.MB_STATUS] = tm.Status.DONE
        except _Stopped as stop:
            h[tm.MB_ERROR] = stop.code
            h[tm.MB_STATUS] = tm.Status.ERROR
            self._latched = stop.code in (tm.MailboxError.STOPPED, tm.MailboxError.STALE_PC_HEARTBEAT) or self._latched
        except Exception:  # the program must keep serving
            log.exception("mailbox command %s failed", seq)
            h[tm.MB_ERROR] = tm.MailboxError.STOPPED
            h[tm.MB_STATUS] = tm.Status.ERROR
        finally:
            h[tm.MB_DONE] = seq
            self._busy = False
            await self._on_twin(self.on_change)

    async def _grip(self, closed: bool) -> None:
        seen = await self._on_twin(self.twin.grip, closed)
        self.bits["coil"][tm.END_DO0] = closed
        self.holding[tm.MB_GRIPPER] = int(closed)
        observed = tm.Observed.NONE
        if seen.startswith("picked"):
            observed = tm.Observed.PICKED
        elif seen.startswith("released"):
            observed = tm.Observed[f"RELEASED_TO_{seen.rsplit(' ', 1)[1].upper()}"]
        self.holding[tm.MB_OBSERVED] = observed
        await asyncio.sleep(0.3 * self.scale)
        self.motion_s += 0.3
        self._write_motion_time()

    async def _move(self, seq: int, code: tm.Command, target: list[float], speed: int, blend: int) -> None:
        start = self.twin.joints.copy()
        if code is tm.Command.MOVE_PTP_JOINTS:
            goal = np.array(target)
        else:
            goal = inverse(target, start, self.tool)
            if goal is None:
                raise _Stopped(tm.MailboxError.UNREACHABLE)
        duration = joint_move_time(start, goal, speed, blend)  # blended: the program goes on inside the blend
        wall = duration * self.scale
        steps = max(2, int(wall / TICK_S))
        self._stop_requested = False
        stale_after = 4 * self.config.arm.modbus.heartbeat_s
        try:
            for k, q in enumerate(interpolate(start, goal, steps)[1:]):
                self._motion = {"seq": seq, "done": k / (steps - 1)}
                if self._stop_requested or self._faulted():
                    self._stop_requested = False
                    raise _Stopped(tm.MailboxError.STOPPED)
                if time.monotonic() - self._pc_beat[1] > stale_after:
                    raise _Stopped(tm.MailboxError.STALE_PC_HEARTBEAT)  # the PC is gone: stop
                await self._on_twin(self.twin.set_joints, q)
                await asyncio.sleep(wall / steps)
        finally:
            self._motion = None
        await self._on_twin(self.twin.set_joints, goal)
        self.motion_s += duration
        self._write_motion_time()

    async def _vision_job(self) -> None:
        if not self.vision_posting:
            return
        jpeg = await self._on_twin(self._photo)
        try:
            reply = await self._loop.run_in_executor(self._vision_worker, post_photo, self.vision_url, jpeg)
        except (OSError, ValueError, http.client.HTTPException) as exc:  # no server, an HTTP error, not JSON
            log.warning("the vision job's post to %s failed: %s", self.vision_url, exc)
            raise _Stopped(tm.MailboxError.VISION_FAILED) from None
        self.vision_replies.append(reply)
        if not isinstance(reply, dict) or reply.get("message") != "success":
            raise _Stopped(tm.MailboxError.VISION_FAILED)

    def _photo(self) -> bytes:
        """The eye-in-hand camera's picture from where the arm stands, as the Vision node sends it."""
        quality = [cv2.IMWRITE_JPEG_QUALITY, self.config.camera.jpeg_quality]
        return cv2.imencode(".jpg", self.twin.render(), quality)[1].tobytes()

    def _write_motion_time(self) -> None:
        for i, reg in enumerate(tm.floats_to_registers([self.motion_s])):
            self.holding[tm.MB_MOTION_S + i] = reg

    def close(self) -> None:
        async def stop():
            self._program_task.cancel()
            await self._server.shutdown()
        asyncio.run_coroutine_threadsafe(stop(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        self._twin_worker.shutdown(wait=True)
        self._vision_worker.shutdown(wait=True)


def post_photo(url: str, jpeg: bytes) -> dict:
    """POST ``jpeg`` as TMflow's Vision node does (multipart form file ``file``); the JSON answer."""
    boundary = uuid.uuid4().hex
    body = (f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="image.jpg"\r\n'
            f"Content-Type: image/jpeg\r\n\r\n".encode() + jpeg + f"\r\n--{boundary}--\r\n".encode())
    request = urllib.request.Request(url, data=body, headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
    with urllib.request.urlopen(request, timeout=VISION_POST_TIMEOUT_S) as answer:
        return json.loads(answer.read())
