"""The arm's device interface, and the one place that picks its implementation by config.

A backend executes motions and gripper changes and reports the arm's state; it does not check
the workspace (the controller does that before anything reaches a backend).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from services.core.config import CellConfig


@dataclass
class ArmReading:
    pose: list[float]  # TCP, TM convention
    joints: list[float]
    gripper_closed: bool
    robot_time_s: float = 0.0  # seconds of motion a real arm would have taken
    connected: bool = True
    fault: str | None = None
    extra: dict = field(default_factory=dict)


class ArmBackend(Protocol):
    def move_joints(self, joints: list[float], speed_percent: int) -> float:
        """Move to joint angles (deg) through a joint-space trajectory; return its robot time (s)."""

    def move_pose(self, pose: list[float], joints: list[float], speed_percent: int, blend_percent: int = 0) -> float:
        """Move the TCP to ``pose`` (PTP); ``joints`` is the checked IK solution the twin follows;
        ``blend_percent`` > 0: pass the point without stopping, into the next move (TMflow's blend)."""

    def grip(self, closed: bool) -> str:
        """Close (squeeze the suction ball) or open the gripper; return what the device observed
        ("picked AS", "released AS to rack", "none", or "unknown" where it cannot tell)."""

    def vision_job(self) -> None:
        """Run the robot's vision job: TMflow's Vision node photographs from where the arm is and
        posts the picture to the camera service's TMvision server (camera.backend = "tmvision")."""

    def read(self) -> ArmReading:
        ...

    def stop(self) -> None:
        """Stop motion at once."""

    def clear_fault(self) -> None:
        ...

    def close(self) -> None:
        ...


def make_backend(config: "CellConfig", twin=None) -> ArmBackend:
    """The backend ``arm.backend`` names; imported lazily so an SDK loads only when used."""
    from services.core.config import ArmBackend as Kind

    if config.arm.backend is Kind.SIM:
        from .twin import TwinBackend

        return TwinBackend(config, twin)
    from .modbus import ModbusBackend

    return ModbusBackend(config)
