"""The arm service: ``{prefix}/arm/@cmd/{move,grip,get_card,take_card,overview_pose,photo_pose,play_card,
carry,vision_job,clear_fault}`` and ``{prefix}/arm/state``. With ``arm.backend = "sim"`` it also hosts the twin's Zenoh face."""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import zenoh

from services.core.cli import run_service
from services.core.config import ArmBackend as Kind, CellConfig
from services.core.zservice import Service
from .backend import make_backend
from .controller import ArmController
from .ops import OpsRecord, ops_path

log = logging.getLogger("poker.arm")
Six = tuple[float, float, float, float, float, float]
WATCH_S = 0.1  # how often the state of a backend that changes on its own is looked at
ROTATION_LIMIT_DEG = 360.0  # a pose's rx, ry, rz beyond this are a typing error, not a turn
OFFSET_LIMITS = (100.0, 20.0)  # another look from the photo pose: at most this far (mm) and turned (deg)


def _check_rotations(pose: Six, key: str) -> None:
    for axis, value in zip(("rx", "ry", "rz"), pose[3:]):
        if abs(value) > ROTATION_LIMIT_DEG:
            raise ValueError(f"{key}: {axis} {value:g} is outside -{ROTATION_LIMIT_DEG:g}..{ROTATION_LIMIT_DEG:g} degrees")


@dataclass(frozen=True)
class MoveRequest:
    pose: Six | None = None
    joints: Six | None = None
    op: str | None = None  # an operation id: the same op is never executed twice

    def check(self) -> None:
        if (self.pose is None) == (self.joints is None):
            raise ValueError("give exactly one of 'pose' [x, y, z, rx, ry, rz] or 'joints' [6]")
        if self.pose is not None:
            _check_rotations(self.pose, "pose")


@dataclass(frozen=True)
class GripRequest:
    closed: bool


@dataclass(frozen=True)
class GetCardRequest:
    slot: int
    stack: int | None = None  # cards in the get-card box; default 13 - slot
    op: str | None = None


@dataclass(frozen=True)
class CarryRequest:
    """The card on the sucker into rack slot ``slot``, or onto ``place`` ``index``."""

    slot: int | None = None
    place: str | None = None
    index: int | None = None
    op: str | None = None


@dataclass(frozen=True)
class PhotoRequest:
    offset: Six | None = None  # shift from the photo pose, for another look
    op: str | None = None

    def check(self) -> None:
        if self.offset is None:
            return
        mm, deg = OFFSET_LIMITS
        if any(abs(v) > mm for v in self.offset[:3]) or any(abs(v) > deg for v in self.offset[3:]):
            raise ValueError(f"offset {list(self.offset)}: another look moves at most {mm:g} mm and turns at most "
                             f"{deg:g} degrees from the photo pose")


@dataclass(frozen=True)
class TakeCardRequest:
    """A loose card of the deal area (cell.deal = "table") at (x, y) mm, turned yaw_deg, into ``slot``."""

    slot: int
    x: float
    y: float
    yaw_deg: float
    op: str | None = None

    def check(self) -> None:
        _check_rotations((0, 0, 0, 0, 0, self.yaw_deg), "yaw_deg")


@dataclass(frozen=True)
class OpRequest:
    op: str | None = None


@dataclass(frozen=True)
class PlayCardRequest:
    slot: int
    place: str
    index: int
    op: str | None = None


class ArmService:
    def __init__(self, session: zenoh.Session, config: CellConfig, twin=None):
        self.sim = None
        self._own_twin = self._twin(config) if config.arm.backend is Kind.SIM and twin is None else None
        twin = twin or self._own_twin
        self.backend = make_backend(config, twin)
        self.ops = OpsRecord(ops_path(config))
        self.controller = ArmController(config, self.backend, self._changed, self.ops)
        c = self.controller
        self.service = Service(session, config.prefix, "arm", c.state())
        if config.arm.backend is Kind.SIM and self._own_twin is not None:
            from sim.service import SimService

            self.sim = SimService(session, config, twin)
        self.service.command("move", lambda r: c.move_pose(r.pose, r.op) if r.pose else c.move_joints(r.joints, r.op),
                             MoveRequest)
        self.service.command("grip", lambda r: c.grip(r.closed), GripRequest)
        self.service.command("get_card", lambda r: c.get_card(r.slot, r.stack, r.op), GetCardRequest)
        self.service.command("play_card", lambda r: c.play_card(r.slot, r.place, r.index, r.op), PlayCardRequest)
        self.service.command("carry", lambda r: c.carry(r.slot, r.place, r.index, r.op), CarryRequest)
        self.service.command("photo_pose", lambda r: c.photo_pose(r.offset, r.op), PhotoRequest)
        self.service.command("take_card", lambda r: c.take_card(r.slot, r.x, r.y, r.yaw_deg, r.op), TakeCardRequest)
        self.service.command("overview_pose", lambda r: c.overview_pose(r.op), OpRequest)
        self.service.command("vision_job", c.vision_job)
        self.service.command("clear_fault", c.clear_fault)
        self._stop = threading.Event()
        self._watcher = None
        if config.arm.backend is Kind.MODBUS:  # faults and lost links come between commands too
            self._watcher = threading.Thread(target=self._watch, name="arm-state", daemon=True)
            self._watcher.start()

    @staticmethod
    def _twin(config: CellConfig):
        """The twin this service hosts, its world kept in a file so that it outlives a restart."""
        from sim.twin import Twin, world_path

        twin = Twin(config, world_path(config))
        if twin.restored:
            log.info("the twin's world is restored from %s", twin.world)
        return twin

    def _watch(self) -> None:
        while not self._stop.wait(WATCH_S):
            self.controller.notify()

    def _changed(self, state: dict) -> None:
        self.service.update_state(**state)
        if self.sim is not None:
            self.sim.refresh()

    def close(self) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=2)
        if self.sim is not None:
            self.sim.close()
        self.service.close()
        self.backend.close()
        self.ops.close()
        if self._own_twin is not None:
            self._own_twin.close()


def main(argv=None) -> int:
    return run_service("poker-arm", "TM5-900 arm service", ArmService, argv)
