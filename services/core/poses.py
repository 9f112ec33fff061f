"""Poses in the TM convention: ``[x, y, z, rx, ry, rz]`` in mm and degrees, R = Rz(rz) Ry(ry) Rx(rx)
(fixed-axis X-Y-Z), to and from 4x4 homogeneous transforms in mm."""
from __future__ import annotations

import math

import numpy as np


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def pose_to_matrix(pose) -> np.ndarray:
    """TM pose (mm, deg) to a 4x4 homogeneous transform (mm)."""
    x, y, z, rx, ry, rz = pose
    T = np.eye(4)
    T[:3, :3] = rot_z(math.radians(rz)) @ rot_y(math.radians(ry)) @ rot_x(math.radians(rx))
    T[:3, 3] = (x, y, z)
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """4x4 transform to a TM pose; at ry = +/-90 deg rx is set to 0."""
    R = T[:3, :3]
    ry = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(ry)) > 1e-9:
        rx = math.atan2(R[2, 1], R[2, 2])
        rz = math.atan2(R[1, 0], R[0, 0])
    else:
        rx = 0.0
        rz = math.atan2(-R[0, 1], R[1, 1])
    return np.array([*T[:3, 3], math.degrees(rx), math.degrees(ry), math.degrees(rz)])
