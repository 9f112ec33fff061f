"""The arm's domain layer: the safety envelope, skill execution, and the arm's state.

Every motion is checked before it reaches the backend: inside the configured workspace box,
not below the table, and reachable by the TM5-900 within its joint limits (closed-form IK);
a skill is checked whole before its first motion, so a refused skill moves nothing.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from services.core.cell import PLACE_SIZES, Geometry
from services.core.config import CellConfig
from services.core.errors import BadRequest, DoublePick, Fault, Interrupted, NotReady, SkillFailed, UnreachablePose
from . import skills
from .backend import ArmBackend, ArmReading
from .ops import OpsRecord
from services.core.poses import matrix_to_pose, pose_to_matrix
from .kinematics import JOINT_LIMITS, Tool, forward, inverse
from .trajectory import interpolate

PATH_SAMPLES = 12


class ArmController:
    def __init__(self, config: CellConfig, backend: ArmBackend, on_change: Callable[[dict], None] = lambda s: None,
                 ops: OpsRecord | None = None):
        self.config = config
        self.geometry = Geometry(config.cell)
        self.tool = Tool(config.cell.tool)
        self.backend = backend
        self.on_change = on_change
        self._busy = threading.Lock()
        self._notifying = threading.Lock()
        self.activity = "idle"
        self.last_error: str | None = None
        self.ops = ops or OpsRecord(":memory:")  # op id -> started / done with its reply
        self._running_op: str | None = None  # the op this process runs now (started, and not cut)

    # --- the envelope ----------------------------------------------------------------------
    def check_pose(self, T: np.ndarray, current_joints, label: str = "") -> np.ndarray:
        """The joint solution for TCP ``T``, or UnreachablePose naming the pose and why."""
        pose = matrix_to_pose(T)
        where = f"{label + ': ' if label else ''}pose [{', '.join(f'{v:.1f}' for v in pose)}]"
        lo, hi = np.array(self.config.cell.workspace_min), np.array(self.config.cell.workspace_max)
        p = T[:3, 3]
        if p[2] < self.config.cell.table_z + lo[2]:
            raise UnreachablePose(f"{where} is below the table (z {p[2]:.1f} mm)")
        outside = [f"{axis} {v:.1f} not in [{a:.0f}, {b:.0f}]" for axis, v, a, b in zip("xyz", p, lo, hi) if not a <= v <= b]
        if outside:
            raise UnreachablePose(f"{where} is outside the workspace ({'; '.join(outside)})")
        joints = inverse(pose, current_joints, self.tool)
        if joints is None:
            raise UnreachablePose(f"{where} is out of the arm's reach within its joint limits")
        self._check_path(current_joints, joints, where)
        return joints

    def _check_path(self, start, goal, where: str) -> None:
        floor = self.config.cell.table_z + self.config.cell.workspace_min[2]
        for q in interpolate(start, goal, PATH_SAMPLES)[1:-1]:
            z = (forward(q) @ self.tool.matrix)[2, 3]
            if z < floor:
                raise UnreachablePose(f"{where}: the way there passes below the table (z {z:.0f} mm)")

    def check_joints(self, joints) -> np.ndarray:
        q = np.asarray(joints, float)
        bad = [f"J{i + 1} {v:.1f} not within +/-{lim:.0f}" for i, (v, lim) in enumerate(zip(q, JOINT_LIMITS)) if abs(v) > lim]
        if bad:
            raise UnreachablePose(f"joints {q.round(1).tolist()}: {'; '.join(bad)}")
        self.check_pose(forward(q) @ self.tool.matrix, q, "joint target")
        return q

    # --- running -----------------------------------------------------------------------------
    def state(self) -> dict:
        r: ArmReading = self.backend.read()
        return {"pose": r.pose, "joints": r.joints, "gripper": "closed" if r.gripper_closed else "open",
                "busy": self._busy.locked(), "activity": self.activity, "fault": r.fault,
                "connected": r.connected, "robot_time_s": r.robot_time_s, "last_error": self.last_error,
                "completed_ops": self.ops.recent(), "backend": self.config.arm.backend.value, **r.extra}

    def notify(self) -> None:
        """Hand the state to ``on_change``; made and handed over under one lock, so a state made
        earlier on another thread never lands after a newer one."""
        with self._notifying:
            self.on_change(self.state())

    def _run(self, activity: str, plan: list[skills.Step], op: str | None = None) -> dict:
        """Run a plan. ``op`` names the operation: asked again with the same op (after a lost
        reply or a restarted caller), the arm answers what it did and does not move twice; an op
        an earlier arm process started and never finished is refused as ``interrupted``."""
        done = self._finished(op) if op is not None else None
        if done is not None:
            return done
        if not self._busy.acquire(blocking=False):
            raise NotReady(f"the arm is busy ({self.activity})")
        try:
            reading = self.backend.read()
            if reading.fault:
                raise Fault(f"the arm is in fault: {reading.fault}; clear it first")
            joints = np.array(reading.joints)
            solutions = []
            for step in plan:  # validate the whole plan before the first motion
                if isinstance(step, skills.Move):
                    joints = self.check_pose(step.target, joints, step.label)
                    solutions.append(joints)
            self.activity = activity
            self.notify()
            started, robot_before = time.monotonic(), reading.robot_time_s
            if op is not None:
                self._running_op = op  # before the record: a second ask meanwhile is told it runs
                self.ops.start(op, activity)
            events = self._execute(plan, solutions)
            self.last_error = None
            reply = {"done": activity, "events": events, "wall_s": round(time.monotonic() - started, 3),
                     "robot_s": round(self.backend.read().robot_time_s - robot_before, 3)}
            if op is not None:
                self.ops.finish(op, reply)
            return reply
        except Exception as exc:
            self.last_error = f"{activity}: {exc}"
            if op is not None:
                self.ops.forget(op)  # this process saw where it stopped: asking again runs it again
            raise
        finally:
            self.activity = "idle"
            self._running_op = None
            self._busy.release()
            self.notify()

    def _finished(self, op: str) -> dict | None:
        """The reply of ``op`` when it finished before; None when it never started."""
        record = self.ops.get(op)
        if record is None:
            return None
        if record["status"] == "done":
            return {**record["reply"], "repeated": True}
        if op == self._running_op:
            raise NotReady(f"{record['activity']} (op {op}) is running: ask again once it is done")
        raise Interrupted(f"{record['activity']} (op {op}) was cut in the middle by a restart of the arm service: "
                          "where its card is now the arm cannot know, so it does not run it again")

    def _execute(self, plan, solutions) -> list[str]:
        speed = self.config.arm.speed_percent
        events, moves = [], iter(solutions)
        for k, step in enumerate(plan):
            if isinstance(step, skills.Move):
                into_a_move = k + 1 < len(plan) and isinstance(plan[k + 1], skills.Move)  # a grip waits for a stop
                self.backend.move_pose(matrix_to_pose(step.target).tolist(), next(moves).tolist(), speed,
                                       step.blend if into_a_move else 0)
                continue
            seen = self.backend.grip(step.closed)
            if seen not in ("none", "unknown"):
                events.append(seen)
            if step.single and " and " in seen:
                raise DoublePick(f"{step.label}: the sucker took more than one card ({seen.removeprefix('picked ')})")
            if step.expect and seen != "unknown" and not step.satisfied_by(seen):
                wanted = step.expect + (f" to {step.to}" if step.to else "")
                raise SkillFailed(f"{step.label}: expected the sucker to have {wanted} a card, "
                                  f"but it reports {seen!r}")
        return events

    # --- commands ---------------------------------------------------------------------------
    def move_pose(self, pose, op: str | None = None) -> dict:
        return self._run("move", [skills.Move(pose_to_matrix(pose), "move")], op)

    def move_joints(self, joints, op: str | None = None) -> dict:
        q = self.check_joints(joints)
        return self._run("move", [skills.Move(forward(q) @ self.tool.matrix, "move")], op)

    def grip(self, closed: bool) -> dict:
        return self._run("grip", [skills.Grip(closed, label="grip")])

    def get_card(self, slot: int, stack: int | None = None, op: str | None = None) -> dict:
        _check_slot(slot)
        stack = 13 - slot if stack is None else stack
        if not 1 <= stack <= 13:
            raise BadRequest(f"stack {stack}: the get-card box holds 1..13 cards")
        return self._run(f"get_card {slot}", skills.get_card(self.geometry, slot, stack), op)

    def take_card(self, slot: int, x: float, y: float, yaw_deg: float, op: str | None = None) -> dict:
        """A loose card at (x, y), turned ``yaw_deg``, from the deal area into rack slot ``slot``."""
        _check_slot(slot)
        return self._run(f"take_card ({x:.0f}, {y:.0f}) -> {slot}", skills.take_loose(self.geometry, slot, x, y, yaw_deg), op)

    def overview_pose(self, op: str | None = None) -> dict:
        return self._run("overview_pose", skills.overview(self.geometry), op)

    def play_card(self, slot: int, place: str, index: int, op: str | None = None) -> dict:
        _check_slot(slot)
        self._check_place(place, index)
        return self._run(f"play_card {slot}->{place}{index}", skills.play_card(self.geometry, slot, place, index), op)

    def carry(self, slot: int | None, place: str | None, index: int | None, op: str | None = None) -> dict:
        """The card on the sucker, lifted clear, into rack slot ``slot`` or onto ``place`` ``index``:
        the end of a get-card or play-card that was cut after its pick."""
        tail, where = self._carry_plan(slot, place, index)
        done = self._finished(op) if op is not None else None
        if done is not None:
            return done  # asked again: what it did, even though the sucker is empty now
        reading = self.backend.read()
        if reading.extra.get("holding", "unknown") is None:  # a backend that can tell says so
            raise NotReady(f"the sucker holds no card: nothing to carry to {where}")
        lift = skills.raised(pose_to_matrix(reading.pose), self.config.cell.approach_mm)
        return self._run(f"carry to {where}", [skills.Move(lift, "lift clear"), *tail], op)

    def _carry_plan(self, slot: int | None, place: str | None, index: int | None) -> tuple[list, str]:
        if (slot is None) == (place is None):
            raise BadRequest("give either 'slot' (a rack slot) or 'place' and 'index'")
        if slot is not None:
            _check_slot(slot)
            return skills.carry_to_rack(self.geometry, slot), f"rack slot {slot}"
        self._check_place(place, index)
        return skills.carry_to_play(self.geometry, place, index), f"{place} {index}"

    def photo_pose(self, offset: list[float] | None = None, op: str | None = None) -> dict:
        """The photo pose, or the photo pose shifted by ``offset`` (mm, deg) for another look."""
        pose = np.array(self.config.cell.photo_pose) + (np.asarray(offset, float) if offset is not None else 0.0)
        return self._run("photo_pose", [skills.Move(pose_to_matrix(pose), "photo pose")], op)

    def vision_job(self) -> dict:
        """The robot's vision job, from where the arm stands. It moves nothing, so it takes no op
        and never holds the arm busy: the skill after a photo starts at once, and its first
        motion waits in the backend for the job (TMflow runs one mailbox command at a time)."""
        if self._busy.locked():
            raise NotReady(f"the arm is busy ({self.activity}): a photo waits until it stands still")
        started = time.monotonic()
        self.backend.vision_job()
        return {"done": "vision_job", "wall_s": round(time.monotonic() - started, 3)}

    @staticmethod
    def _check_place(place: str, index: int | None) -> None:
        if place not in PLACE_SIZES:
            raise BadRequest(f"place {place!r} is not one of front, middle, back")
        if index is None or not 0 <= index < PLACE_SIZES[place]:
            raise BadRequest(f"index {index} is outside the {place}'s 0..{PLACE_SIZES[place] - 1}")

    def clear_fault(self) -> dict:
        self.backend.clear_fault()
        self.notify()
        return {"fault": self.backend.read().fault}


def _check_slot(slot: int) -> None:
    if not 0 <= slot < 13:
        raise BadRequest(f"slot {slot} is not a rack slot 0..12")
