"""TM5-900 kinematics: the DH chain (facts/tm5-900.md), poses in the TM convention, and a
closed-form inverse returning every branch.

Poses are ``[x, y, z, rx, ry, rz]`` in mm and degrees with R = Rz(rz) Ry(ry) Rx(rx); joint angles
in degrees. The chain is standard DH: T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.core.poses import matrix_to_pose, pose_to_matrix, rot_x, rot_z

# theta offset, alpha, a, d (deg, deg, mm, mm)
DH = np.array([
    [0.0, -90.0, 0.0, 145.2],
    [-90.0, 0.0, 429.0, 0.0],
    [0.0, 0.0, 411.5, 0.0],
    [90.0, 90.0, 0.0, -122.3],
    [0.0, 90.0, 0.0, 106.0],
    [0.0, 0.0, 0.0, 113.15],
])
JOINT_LIMITS = np.array([270.0, 180.0, 155.0, 180.0, 180.0, 270.0])  # +/- deg
JOINT_SPEEDS = np.array([180.0, 180.0, 180.0, 225.0, 225.0, 225.0])  # deg/s


def dh_transform(theta: float, offset: float, alpha: float, a: float, d: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_z(theta + offset) @ rot_x(alpha)
    T[:3, 3] = rot_z(theta + offset) @ np.array([a, 0.0, d])
    return T


def forward(joints_deg) -> np.ndarray:
    """Flange transform (mm) for joint angles in degrees."""
    T = np.eye(4)
    for q, (off, alpha, a, d) in zip(np.radians(joints_deg), DH):
        T = T @ dh_transform(q, math.radians(off), math.radians(alpha), a, d)
    return T


def forward_pose(joints_deg) -> np.ndarray:
    return matrix_to_pose(forward(joints_deg))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def inverse_all(T: np.ndarray) -> list[np.ndarray]:
    """Every joint solution (degrees, each angle in (-180, 180]) reaching flange transform T."""
    d1, a2, a3, d4, d5, d6 = DH[0, 3], DH[1, 2], DH[2, 2], DH[3, 3], DH[4, 3], DH[5, 3]
    off2, off4 = math.radians(DH[1, 0]), math.radians(DH[3, 0])
    p, z6 = T[:3, 3], T[:3, 2]
    p5 = p - d6 * z6
    r = math.hypot(p5[0], p5[1])
    if r < abs(d4) - 1e-9:
        return []
    phi = math.atan2(p5[1], p5[0])
    alpha = math.asin(max(-1.0, min(1.0, d4 / r)))
    solutions = []
    for theta1 in (phi - alpha, phi - (math.pi - alpha)):
        T01 = dh_transform(theta1, 0.0, math.radians(DH[0, 1]), 0.0, d1)
        T16 = np.linalg.inv(T01) @ T
        M, p16 = T16[:3, :3], T16[:3, 3]
        c5 = max(-1.0, min(1.0, -M[2, 2]))
        for theta5 in (math.acos(c5), -math.acos(c5)):
            s5 = math.sin(theta5)
            if abs(s5) < 1e-9:  # wrist singularity: theta6 is free, keep it at zero
                theta6 = 0.0
            else:
                theta6 = math.atan2(-M[2, 1] / s5, M[2, 0] / s5)
            B = np.array([[math.cos(theta5), 0, s5], [0, -1, 0], [s5, 0, -math.cos(theta5)]]) @ rot_z(theta6)
            Rpsi = M @ B.T
            psi = math.atan2(Rpsi[1, 0], Rpsi[0, 0])
            wrist = np.array([math.cos(psi) * d6 * s5 + math.sin(psi) * d5,
                              math.sin(psi) * d6 * s5 - math.cos(psi) * d5])
            x, y = p16[:2] - wrist
            c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
            if abs(c3) > 1 + 1e-9:
                continue
            c3 = max(-1.0, min(1.0, c3))
            for theta3 in (math.acos(c3), -math.acos(c3)):
                t2 = math.atan2(y, x) - math.atan2(a3 * math.sin(theta3), a2 + a3 * math.cos(theta3))
                theta4 = psi - t2 - theta3 - off4
                q = np.array([theta1, t2 - off2, theta3, theta4, theta5, theta6])
                solutions.append(np.degrees([_wrap(v) for v in q]))
    return solutions


@dataclass(frozen=True)
class Tool:
    """The TCP (suction cup tip) relative to the flange, as a TM pose."""

    offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def matrix(self) -> np.ndarray:
        return pose_to_matrix(self.offset)


def nearest_within_limits(solutions: list[np.ndarray], current) -> np.ndarray | None:
    """The solution nearest ``current`` (largest joint move smallest), each angle taken at the
    2*pi-equivalent nearest the current one, within the joint limits; None when none fits."""
    current = np.asarray(current, float)
    best, best_cost = None, math.inf
    for q in solutions:
        q = q.copy()
        for i in range(6):
            candidates = [q[i] + k * 360.0 for k in (-1, 0, 1) if abs(q[i] + k * 360.0) <= JOINT_LIMITS[i]]
            if not candidates:
                break
            q[i] = min(candidates, key=lambda v: abs(v - current[i]))
        else:
            cost = float(np.max(np.abs(q - current) / JOINT_SPEEDS))
            if cost < best_cost:
                best, best_cost = q, cost
    return best


def inverse(pose, current, tool: Tool = Tool()) -> np.ndarray | None:
    """Joint angles reaching TCP ``pose`` nearest ``current`` within limits, or None."""
    flange = pose_to_matrix(pose) @ np.linalg.inv(tool.matrix)
    return nearest_within_limits(inverse_all(flange), current)
