"""The arm backend for a real TM5-900: Modbus/TCP to the controller (pymodbus, async client on
its own event loop), state from the documented register map, motion and gripper through the
project's mailbox served by the TMflow program of docs/tmflow-mailbox.md.

- A lost connection is retried with backoff and reported in the state.
- A command is never executed twice: it carries a sequence number; after a reconnect the
  robot's ack tells whether it was taken, and only a command the robot never took is re-sent.
- Heartbeats both ways: the PC writes its counter; a robot counter that stops moving, an e-stop,
  a robot error or a stopped project puts the backend in fault, and nothing moves until cleared.
  So does a heartbeat that fails other than by a lost link (the controller refuses it, or its
  reply makes no sense): the state then would only look healthy.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import replace

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusException

from services.core.config import CellConfig
from services.core.errors import Fault, Timeout, TransportError, UnreachablePose, VisionFailed
from . import tm_map as tm
from .backend import ArmReading

logging.getLogger("pymodbus").setLevel(logging.WARNING)  # its debug log traces every frame
log = logging.getLogger("poker.arm.modbus")
POLL_S = 0.02


class DeviceError(TransportError):
    """The controller answered, but with a Modbus exception or a malformed reply."""

    code = "device_error"


def _exception_text(code) -> str:
    try:
        name = ExcCodes(code).name.lower().replace("_", " ")
    except ValueError:
        return f"Modbus exception {code}"
    return f"Modbus exception {code}, {name}" + (" (an unmapped address)" if code == ExcCodes.ILLEGAL_ADDRESS else "")


class ModbusBackend:
    def __init__(self, config: CellConfig):
        self.settings = config.arm.modbus
        self.config = config
        self.fault: str | None = None
        self.connected = False
        self.last_transport_error: str | None = None
        self._seq = 0
        self._pc_beat = 0
        self._robot_beat = (None, time.monotonic())
        self._command_lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="modbus", daemon=True)
        self._thread.start()
        self._client = self._run(self._make_client(), 5.0)
        self._reading = ArmReading([0.0] * 6, [0.0] * 6, False, connected=False)
        self._connect_lock = asyncio.Lock()
        self._heartbeat = asyncio.run_coroutine_threadsafe(self._heartbeat_loop(), self._loop)

    # --- plumbing ------------------------------------------------------------------------------
    def _run(self, coro, timeout: float):
        future = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return future.result(timeout)
        except TimeoutError:
            future.cancel()
            raise Timeout(f"the controller at {self.settings.host}:{self.settings.port} did not answer in {timeout:.0f} s") from None

    async def _make_client(self) -> AsyncModbusTcpClient:
        # created on its own loop; reconnection is this backend's, with its own backoff
        return AsyncModbusTcpClient(self.settings.host, port=self.settings.port, timeout=self.settings.timeout_s,
                                    retries=0, reconnect_delay=0)

    async def _ensure_connected(self) -> None:
        async with self._connect_lock:
            await self._connect()

    async def _connect(self) -> None:
        delay = 0.1
        deadline = time.monotonic() + self.settings.reconnect_max_s * 3
        while not self._client.connected:
            try:
                await self._client.connect()
            except (ModbusException, OSError) as exc:
                self.last_transport_error = str(exc)
            if self._client.connected:
                break
            self.connected = False
            if time.monotonic() > deadline:
                raise TransportError(f"no connection to the controller at {self.settings.host}:{self.settings.port}"
                                     f" ({self.last_transport_error or 'refused'})")
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.settings.reconnect_max_s)
        if not self.connected:
            await self._sync_sequence()  # connected means: the controller answers, not just TCP
            self.connected = True

    async def _sync_sequence(self) -> None:
        """Continue numbering after what the robot last took (a restarted PC never reuses one)."""
        regs = await self._read_holding(*tm.MB_ROBOT_AREA)
        self._seq = max(self._seq, regs[0])

    async def _call(self, what: str, request):
        """One Modbus request: transport failures raise TransportError, device faults DeviceError."""
        try:
            reply = await request()
        except (ModbusException, OSError, asyncio.TimeoutError) as exc:
            self.connected = False
            self._client.close()
            raise TransportError(f"{what}: {exc}") from None
        if reply.isError():
            raise DeviceError(f"{what}: the controller answered {_exception_text(getattr(reply, 'exception_code', None))}")
        return reply

    async def _read_holding(self, address: int, count: int) -> list[int]:
        reply = await self._call(f"read holding {address}+{count}", lambda: self._client.read_holding_registers(address, count=count, device_id=self.settings.unit_id))
        if len(reply.registers) != count:
            raise DeviceError(f"read holding {address}: expected {count} registers, got {len(reply.registers)}")
        return reply.registers

    async def _read_input(self, address: int, count: int) -> list[int]:
        reply = await self._call(f"read input {address}+{count}", lambda: self._client.read_input_registers(address, count=count, device_id=self.settings.unit_id))
        if len(reply.registers) != count:
            raise DeviceError(f"read input {address}: expected {count} registers, got {len(reply.registers)}")
        return reply.registers

    async def _read_bits(self, address: int, count: int) -> list[bool]:
        reply = await self._call(f"read inputs {address}+{count}", lambda: self._client.read_discrete_inputs(address, count=count, device_id=self.settings.unit_id))
        return list(reply.bits[:count])  # pymodbus pads bits to a multiple of 8

    async def _write(self, address: int, values: list[int]) -> None:
        await self._call(f"write {address}", lambda: self._client.write_registers(address, values, device_id=self.settings.unit_id))

    # --- heartbeat and state -----------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        while True:
            try:
                await self._ensure_connected()
                self._pc_beat = (self._pc_beat + 1) & 0xFFFF
                await self._write(tm.MB_PC_HEARTBEAT, [self._pc_beat])
                await self._refresh()
            except DeviceError as exc:
                self._set_fault(f"the controller refused the heartbeat: {exc}")
            except TransportError as exc:
                self.connected = False
                self.last_transport_error = str(exc)
            except Exception as exc:  # the heartbeat never stops, and its failure is a fault
                log.exception("heartbeat")
                self._set_fault(f"the heartbeat failed: {type(exc).__name__}: {exc}")
            await asyncio.sleep(self.settings.heartbeat_s)

    def _set_fault(self, why: str) -> None:
        if self.fault is None:
            self.fault = why
            log.warning("fault: %s", why)

    async def _refresh(self) -> None:
        pose = tm.registers_to_floats(await self._read_input(tm.TCP_POSE_TOOL, 12))
        joints = tm.registers_to_floats(await self._read_input(tm.JOINTS, 12))
        di = await self._read_bits(tm.DI_LINK, 9)
        robot = await self._read_holding(*tm.MB_ROBOT_AREA)
        last_error = await self._read_input(tm.LAST_ERROR, 2)
        beat = robot[tm.MB_ROBOT_HEARTBEAT - tm.MB_ACK]
        now = time.monotonic()
        if beat != self._robot_beat[0]:
            self._robot_beat = (beat, now)
        reasons = []
        if di[tm.DI_ESTOP - tm.DI_LINK]:
            reasons.append("emergency stop pressed")
        if di[tm.DI_ERROR - tm.DI_LINK]:
            reasons.append(f"robot error, code {(last_error[0] << 16) | last_error[1]:#x}")
        if not di[tm.DI_RUNNING - tm.DI_LINK]:
            reasons.append("the TMflow project is not running")
        if now - self._robot_beat[1] > 4 * self.settings.heartbeat_s:
            reasons.append(f"the robot's mailbox heartbeat stopped {now - self._robot_beat[1]:.1f} s ago")
        if reasons:
            self._set_fault("; ".join(reasons))
        motion_s = tm.registers_to_floats(robot[tm.MB_MOTION_S - tm.MB_ACK:tm.MB_MOTION_S - tm.MB_ACK + 2])[0]
        self._reading = ArmReading([round(v, 3) for v in pose], [round(v, 3) for v in joints],
                                   bool(robot[tm.MB_GRIPPER - tm.MB_ACK]), round(motion_s, 3), True, self.fault,
                                   {"conditions": reasons, "transport": self.last_transport_error})

    # --- commands ---------------------------------------------------------------------------------
    async def _command(self, code: tm.Command, target=(0.0,) * 6, speed=100, param=0, blend=0) -> list[int]:
        self._seq = (self._seq % 0xFFFF) + 1
        seq = self._seq
        body = tm.command_registers(seq, code, target, speed, 200, blend, param)
        deadline = time.monotonic() + self.settings.move_timeout_s
        unsent = True  # until a write is known to have landed
        while True:
            try:
                await self._ensure_connected()
                robot = await self._read_holding(*tm.MB_ROBOT_AREA)
                ack, status, error, done = robot[0], robot[1], robot[2], robot[3]
                if ack == seq and done == seq:
                    if status == tm.Status.ERROR:
                        await self._refresh()  # why it stopped: e-stop, robot error, project stopped
                        self._raise_mailbox_error(tm.MailboxError(error), code)
                    return robot
                if ack != seq and unsent:  # the robot never took it: (re)send, same number
                    await self._write(tm.MB_CODE, body)
                    await self._write(tm.MB_SEQ, [seq])
                    unsent = False
            except DeviceError:
                raise  # the controller answered: asking again changes nothing
            except TransportError as exc:
                unsent = True  # the robot's ack decides, after the reconnect, whether to send again
                self.last_transport_error = str(exc)
                log.warning("connection lost during command %s (%s); reconnecting", seq, exc)
            if time.monotonic() > deadline:
                raise Timeout(f"command {code.name} (seq {seq}) not done within {self.settings.move_timeout_s:.0f} s")
            await asyncio.sleep(POLL_S)

    def _raise_mailbox_error(self, error: tm.MailboxError, code: tm.Command) -> None:
        if error is tm.MailboxError.UNREACHABLE:
            raise UnreachablePose(f"the controller cannot reach the target of {code.name}")
        if error in (tm.MailboxError.STOPPED, tm.MailboxError.STALE_PC_HEARTBEAT, tm.MailboxError.NOT_CLEARED):
            conditions = self._reading.extra.get("conditions") or []
            why = "; ".join(conditions) if conditions else error.name.lower().replace("_", " ")
            self.fault = f"the robot program stopped {code.name}: {why}"
            raise Fault(self.fault)
        if error is tm.MailboxError.VISION_FAILED:
            raise VisionFailed("the robot's Vision node could not deliver its photo: no answer from the external-"
                               "detection server set in its settings (the camera service, camera.backend = tmvision)")
        raise DeviceError(f"the robot program refused {code.name}: {error.name.lower()}")

    def _guarded(self, code: tm.Command, target=(0.0,) * 6, speed=100, param=0, blend=0) -> list[int]:
        if self.fault:
            raise Fault(f"the arm is in fault: {self.fault}; clear it first")
        with self._command_lock:
            return self._run(self._command(code, target, speed, param, blend), self.settings.move_timeout_s + 5)

    def move_joints(self, joints, speed_percent: int) -> float:
        before = self._reading.robot_time_s
        self._guarded(tm.Command.MOVE_PTP_JOINTS, list(joints), speed_percent)
        self._run(self._refresh(), self.settings.timeout_s * 4)
        return self._reading.robot_time_s - before

    def move_pose(self, pose, joints, speed_percent: int, blend_percent: int = 0) -> float:
        before = self._reading.robot_time_s
        self._guarded(tm.Command.MOVE_PTP_POSE, list(pose), speed_percent, blend=blend_percent)
        self._run(self._refresh(), self.settings.timeout_s * 4)
        return self._reading.robot_time_s - before

    def grip(self, closed: bool) -> str:
        robot = self._guarded(tm.Command.GRIP, param=int(closed))
        return tm.Observed(robot[tm.MB_OBSERVED - tm.MB_ACK]).describe()

    def vision_job(self) -> None:
        self._guarded(tm.Command.VISION_JOB)

    def read(self) -> ArmReading:
        return replace(self._reading, connected=self.connected, fault=self.fault)

    def stop(self) -> None:
        self._run(self._call("stop", lambda: self._client.write_coil(tm.COIL_STOP, True, device_id=self.settings.unit_id)),
                  self.settings.timeout_s * 2)

    def clear_fault(self) -> None:
        self._run(self._refresh(), self.settings.timeout_s * 4)
        conditions = self._reading.extra.get("conditions") or []
        if conditions:
            raise Fault(f"cannot clear: {'; '.join(conditions)}")
        self.fault = None
        with self._command_lock:
            self._run(self._command(tm.Command.CLEAR_FAULT), self.settings.move_timeout_s)

    def read_input_registers(self, address: int, count: int) -> list[int]:
        """Input registers straight from the controller (diagnostics)."""
        async def read():
            await self._ensure_connected()
            return await self._read_input(address, count)
        return self._run(read(), self.settings.timeout_s * 4 + self.settings.reconnect_max_s * 3)

    def close(self) -> None:
        async def shutdown():
            self._heartbeat.cancel()
            self._client.close()
            await asyncio.sleep(0)
        try:
            asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(5)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)
