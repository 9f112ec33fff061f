"""A URDF of the TM5-900 written from its DH table: simple cylinders, true joint frames, limits
and speeds. Joint i's origin is Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1}) Rz(offset_i), so the URDF's
forward kinematics equals the DH chain (checked in the tests)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.arm.kinematics import DH, JOINT_LIMITS, JOINT_SPEEDS
from services.core.poses import matrix_to_pose, rot_x, rot_z

RADIUS = 0.05


def _origin(T: np.ndarray) -> str:
    x, y, z, r, p, yaw = matrix_to_pose(T)
    return (f'<origin xyz="{x / 1000:.6f} {y / 1000:.6f} {z / 1000:.6f}" '
            f'rpy="{math.radians(r):.6f} {math.radians(p):.6f} {math.radians(yaw):.6f}"/>')


def _segment_visual(vec_mm: np.ndarray, colour: str) -> str:
    """A cylinder from the link origin along ``vec_mm`` (skipped when too short), plus a joint ball."""
    parts = [f'<visual><geometry><sphere radius="{RADIUS}"/></geometry><material name="{colour}"/></visual>']
    length = float(np.linalg.norm(vec_mm))
    if length > 1.0:
        z = vec_mm / length
        pitch = math.acos(max(-1.0, min(1.0, z[2])))
        yaw = math.atan2(z[1], z[0])
        mid = vec_mm / 2000
        parts.append(f'<visual><origin xyz="{mid[0]:.6f} {mid[1]:.6f} {mid[2]:.6f}" rpy="0 {pitch:.6f} {yaw:.6f}"/>'
                     f'<geometry><cylinder radius="{RADIUS * 0.8}" length="{length / 1000:.6f}"/></geometry>'
                     f'<material name="{colour}"/></visual>')
    return "".join(parts)


def _link_transform(i: int) -> np.ndarray:
    """The fixed part of the chain after joint i: Tz(d_i) Tx(a_i) Rx(alpha_i) Rz(offset_{i+1})."""
    _, alpha, a, d = DH[i]
    T = np.eye(4)
    T[:3, 3] = (a, 0.0, d)
    T[:3, :3] = rot_x(math.radians(alpha))
    if i + 1 < len(DH):
        T[:3, :3] = T[:3, :3] @ rot_z(math.radians(DH[i + 1, 0]))
    return T


def urdf_text(tool_mm: float = 90.0) -> str:
    links = ['<link name="base_link"><visual><origin xyz="0 0 0.04"/><geometry><cylinder radius="0.08" '
             'length="0.08"/></geometry><material name="grey"/></visual>'
             '<inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>']
    joints = []
    parent = "base_link"
    origin = np.eye(4)  # joint 1 sits at the base, offset 0
    for i in range(6):
        name = f"link{i + 1}"
        T = _link_transform(i)
        vec = np.array([T[0, 3], 0.0, T[2, 3]])  # the link's own translation, in its joint frame
        colour = "white" if i % 2 == 0 else "grey"
        links.append(f'<link name="{name}">{_segment_visual(vec, colour)}'
                     f'<inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')
        joints.append(f'<joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
                      f'{_origin(origin)}<axis xyz="0 0 1"/>'
                      f'<limit lower="{-math.radians(JOINT_LIMITS[i]):.6f}" upper="{math.radians(JOINT_LIMITS[i]):.6f}" '
                      f'effort="100" velocity="{math.radians(JOINT_SPEEDS[i]):.6f}"/></joint>')
        parent, origin = name, T
    links.append('<link name="flange"><inertial><mass value="0.1"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>')
    joints.append(f'<joint name="flange_joint" type="fixed"><parent link="link6"/><child link="flange"/>{_origin(origin)}</joint>')
    links.append(f'<link name="sucker"><visual><origin xyz="0 0 {tool_mm / 2000:.6f}"/><geometry><cylinder radius="0.012" '
                 f'length="{tool_mm / 1000:.6f}"/></geometry><material name="black"/></visual><inertial><mass value="0.1"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>')
    joints.append('<joint name="sucker_joint" type="fixed"><parent link="flange"/><child link="sucker"/>'
                  '<origin xyz="0 0 0" rpy="0 0 0"/></joint>')
    materials = ('<material name="white"><color rgba="0.9 0.9 0.9 1"/></material>'
                 '<material name="grey"><color rgba="0.5 0.55 0.6 1"/></material>'
                 '<material name="black"><color rgba="0.1 0.1 0.1 1"/></material>')
    return f'<?xml version="1.0"?>\n<robot name="tm5_900">{materials}{"".join(links)}{"".join(joints)}</robot>\n'


def write_urdf(path: Path, tool_mm: float = 90.0) -> Path:
    path = Path(path)
    path.write_text(urdf_text(tool_mm))
    return path
