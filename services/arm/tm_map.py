"""The TM5-900 controller's Modbus map (facts/tm5-900.md) and this project's motion mailbox in
the user-defined area. Shared by the Modbus backend and the controller emulator, so the two
can never disagree about an address. The mailbox is documented in docs/tmflow-mailbox.md.
"""
from __future__ import annotations

import enum
import struct

# --- the controller's own registers (0-based protocol addresses) -----------------------------
TCP_POSE = 7001  # FC04, 6 x float32: X Y Z mm, Rx Ry Rz deg, current base, no tool
JOINTS = 7013  # FC04, 6 x float32 deg
TCP_POSE_TOOL = 7025  # FC04, 6 x float32, with tool
ROBOT_STATE = 7215  # FC04 int16: 0 normal, 1 SOS, 2 error, 3 recovery, 4 STO
OPERATION_MODE = 7216  # FC04 int16: 0 manual, 1 auto
LAST_ERROR = 7320  # FC04 int32
DI_LINK, DI_ERROR, DI_RUNNING, DI_EDITING, DI_PAUSED, DI_GET_CONTROL, DI_SAFEGUARD, DI_ESTOP = (
    7200, 7201, 7202, 7203, 7204, 7205, 7207, 7208)  # FC02
COIL_PLAY, COIL_PLAY_PAUSE, COIL_STOP, COIL_SPEED_UP, COIL_SPEED_DOWN, COIL_PAUSE = range(7103, 7109)  # FC05
END_DO0 = 800  # FC01/05: end-module DO0 drives the gripper (1 closes it: squeezes the ball)

# --- the mailbox: the PC writes 9000-9019, the robot program writes 9100-9109 -----------------
MB_SEQ = 9000  # uint16, written last: a new value is a new command
MB_CODE = 9001
MB_SPEED = 9002  # %
MB_ACCEL = 9003  # ms
MB_BLEND = 9004  # %
MB_PARAM = 9005  # uint16 parameter (the gripper: 1 closed, 0 open)
MB_TARGET = 9006  # 6 x float32 (12 registers): pose or joints
MB_CHECKSUM = 9018  # uint16
MB_PC_HEARTBEAT = 9019  # uint16, the PC adds one every heartbeat period
MB_ACK = 9100  # uint16: the last seq the robot took
MB_STATUS = 9101
MB_ERROR = 9102
MB_DONE = 9103  # uint16: the last seq the robot finished
MB_ROBOT_HEARTBEAT = 9104
MB_GRIPPER = 9105  # 0 open, 1 closed
MB_OBSERVED = 9106  # what the gripper observed (Observed)
MB_MOTION_S = 9107  # float32: seconds of motion the robot program has run (its own timer)
MB_PC_AREA = (MB_SEQ, MB_PC_HEARTBEAT - MB_SEQ + 1)
MB_ROBOT_AREA = (MB_ACK, 9)
CHECKSUM_SALT = 0xA5A5


class Command(enum.IntEnum):
    MOVE_PTP_POSE = 1  # PTP("CPP", target, speed, accel, blend, false)
    MOVE_PTP_JOINTS = 2  # PTP("JPP", ...)
    MOVE_LINE_POSE = 3  # Line("CAP", ...)
    GRIP = 4  # end-module DO0 = param
    CLEAR_FAULT = 5  # the program resets its error status
    VISION_JOB = 6  # Vision_DoJob: the Vision node photographs and posts to the PC's external-detection server


class Status(enum.IntEnum):
    IDLE = 0
    BUSY = 1
    DONE = 2
    ERROR = 3


class MailboxError(enum.IntEnum):
    NONE = 0
    BAD_CHECKSUM = 1
    UNKNOWN_COMMAND = 2
    UNREACHABLE = 3
    STALE_PC_HEARTBEAT = 4
    STOPPED = 5  # stop coil, e-stop, or a robot error during the motion
    NOT_CLEARED = 6  # a command while the program is in error: clear it first
    VISION_FAILED = 7  # the Vision node failed: its photo did not reach the external-detection server


class Observed(enum.IntEnum):
    UNKNOWN = 0  # a real sucker cannot tell
    NONE = 1
    PICKED = 2
    RELEASED_TO_RACK = 3
    RELEASED_TO_PLAY = 4
    RELEASED_TO_TABLE = 5

    def describe(self) -> str:
        """As the twin's sucker says it: "picked", "released to rack", "none", "unknown"."""
        if self.name.startswith("RELEASED_TO_"):
            return "released to " + self.name.removeprefix("RELEASED_TO_").lower()
        return self.name.lower()


def floats_to_registers(values) -> list[int]:
    """float32 big-endian, high word first (ABCD), as the TM controller stores them."""
    raw = struct.pack(">" + "f" * len(values), *values)
    return list(struct.unpack(">" + "H" * (len(raw) // 2), raw))


def registers_to_floats(registers) -> list[float]:
    raw = struct.pack(">" + "H" * len(registers), *registers)
    return list(struct.unpack(">" + "f" * (len(raw) // 4), raw))


def checksum(seq: int, body: list[int]) -> int:
    """Over the sequence number and registers 9001-9017."""
    return (sum(body) + seq) & 0xFFFF ^ CHECKSUM_SALT


def command_registers(seq: int, code: Command, target=(0.0,) * 6, speed: int = 100, accel_ms: int = 200,
                      blend: int = 0, param: int = 0) -> list[int]:
    """Registers 9001-9018 of a command (the seq itself goes to 9000, last)."""
    body = [int(code), speed, accel_ms, blend, param, *floats_to_registers(target)]
    return body + [checksum(seq, body)]
