"""The arm backend on the PyBullet twin: joint trajectories timed by the TM joint speeds, the
twin's sucker for the gripper."""
from __future__ import annotations

import threading
import time

import numpy as np

from services.core.config import CellConfig
from services.core.errors import ConfigError, Fault
from .backend import ArmReading
from services.core.poses import matrix_to_pose
from .kinematics import forward_pose
from .trajectory import joint_move_time


class TwinBackend:
    def __init__(self, config: CellConfig, twin=None):
        from sim.twin import Twin

        self.config = config
        self.twin = twin if twin is not None else Twin(config)
        self._owns_twin = twin is None
        self.robot_time = 0.0
        self.fault: str | None = None
        self._lock = threading.Lock()
        self.twin.set_joints(self.twin.joints)

    def move_joints(self, joints, speed_percent: int, blend_percent: int = 0) -> float:
        if self.fault:
            raise Fault(self.fault)
        target = np.asarray(joints, float)
        with self._lock:
            duration = joint_move_time(self.twin.joints, target, speed_percent, blend_percent)
            self.twin.set_joints(target)
            self.robot_time += duration
        if self.config.sim.time_scale > 0:
            time.sleep(duration * self.config.sim.time_scale)
        return duration

    def move_pose(self, pose, joints, speed_percent: int, blend_percent: int = 0) -> float:
        return self.move_joints(joints, speed_percent, blend_percent)

    def grip(self, closed: bool) -> str:
        if self.fault:
            raise Fault(self.fault)
        with self._lock:
            self.robot_time += 0.3  # the gripper's travel
            return self.twin.grip(closed)

    def vision_job(self) -> None:
        raise ConfigError('the twin arm (arm.backend = "sim") runs no TMflow project, so no Vision node posts a '
                          'photo: give it camera.backend = "sim", or drive the twin through the TM emulator '
                          '(arm.backend = "modbus")')

    def read(self) -> ArmReading:
        with self._lock:
            joints = self.twin.joints.copy()
            tcp = matrix_to_pose(self.twin.tcp)
            return ArmReading(_rounded(tcp), _rounded(joints), self.twin.gripper_closed,
                              round(self.robot_time, 3), True, self.fault,
                              {"flange": _rounded(forward_pose(joints)),
                               "holding": str(self.twin.attached) if self.twin.attached else None})

    def stop(self) -> None:
        pass  # twin moves complete atomically

    def clear_fault(self) -> None:
        self.fault = None

    def close(self) -> None:
        if self._owns_twin:
            self.twin.close()


def _rounded(values) -> list[float]:
    return [round(float(v), 3) for v in values]
