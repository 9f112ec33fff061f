"""Joint-space trajectory timing within the TM joint speed limits (trapezoidal, 200 ms ramps; a
move blended into the next one, TMflow's blend percentage, shares that much of its ramp with it)."""
from __future__ import annotations

import numpy as np

from .kinematics import JOINT_SPEEDS

ACCEL_S = 0.2


def joint_move_time(start, goal, speed_percent: int, blend_percent: int = 0) -> float:
    """Seconds a PTP move takes: the slowest joint at its top speed, plus one ramp, less the share
    of the ramp a blend into the next move saves (the arm does not stop at the point)."""
    delta = np.abs(np.asarray(goal, float) - np.asarray(start, float))
    if not delta.any():
        return 0.0
    return float(np.max(delta / (JOINT_SPEEDS * speed_percent / 100.0))) + ACCEL_S * (1 - blend_percent / 100.0)


def interpolate(start, goal, steps: int) -> np.ndarray:
    """``steps`` joint configurations from start to goal (both included), synchronised joints."""
    t = np.linspace(0.0, 1.0, steps)[:, None]
    return np.asarray(start, float) * (1 - t) + np.asarray(goal, float) * t
