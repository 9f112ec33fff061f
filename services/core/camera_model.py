"""The eye-in-hand camera as a model: intrinsics (camera matrix, lens distortion) and the
hand-eye transform (the camera frame in the TCP frame), so that any pixel of a photo taken at a
known TCP pose maps to a ray in the base frame, and the ray to the point where it meets a plane
(the table, a rack slot's card).

The nominal model comes from the config (``camera.intrinsics``' field of view, ``cell.camera_mount``);
a measured one from ``[calibration]`` (``poker-arm calibrate --board``: photos of a ChArUco board).
Pure geometry: no Zenoh, no simulator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .config import CellConfig
from .poses import matrix_to_pose, pose_to_matrix

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class CameraModel:
    K: np.ndarray  # 3x3 camera matrix (pixels)
    dist: np.ndarray  # OpenCV distortion coefficients (k1 k2 p1 p2 [k3 ...])
    hand_eye: np.ndarray  # 4x4: the camera frame (x right, y down, z forward) in the TCP frame, mm
    size: tuple[int, int]  # (width, height) of the photos it describes
    source: str  # "nominal" or "calibrated"

    @classmethod
    def nominal(cls, config: CellConfig) -> "CameraModel":
        """The model the config's drawing gives: a pinhole of ``fov_y_deg``, centred, no distortion."""
        i = config.camera.intrinsics
        f = i.height / 2 / math.tan(math.radians(i.fov_y_deg) / 2)
        K = np.array([[f, 0.0, i.width / 2 - 0.5], [0.0, f, i.height / 2 - 0.5], [0.0, 0.0, 1.0]])
        return cls(K, np.zeros(5), pose_to_matrix(config.cell.camera_mount), (i.width, i.height), "nominal")

    @classmethod
    def from_config(cls, config: CellConfig) -> "CameraModel":
        """The measured model of ``[calibration]`` when the cell has one, else the nominal one."""
        c = config.calibration
        if not c.camera_matrix:
            return cls.nominal(config)
        i = config.camera.intrinsics
        return cls(np.array(c.camera_matrix, float), np.array(c.distortion, float), pose_to_matrix(c.hand_eye),
                   (i.width, i.height), "calibrated")

    def camera_frame(self, tcp: np.ndarray) -> np.ndarray:
        """The camera frame in the base frame when the TCP is at ``tcp`` (4x4)."""
        return tcp @ self.hand_eye

    def project(self, points, tcp: np.ndarray) -> np.ndarray:
        """Pixels of base-frame points (N x 3) in a photo taken at ``tcp``."""
        cam = np.linalg.inv(self.camera_frame(tcp))
        rvec, _ = cv2.Rodrigues(cam[:3, :3])
        pixels, _ = cv2.projectPoints(np.asarray(points, float).reshape(-1, 1, 3), rvec, cam[:3, 3], self.K, self.dist)
        return pixels.reshape(-1, 2)

    def rays(self, pixels, tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The camera centre (3) and unit ray directions (N x 3) in the base frame through ``pixels``."""
        normalised = cv2.undistortPoints(np.asarray(pixels, float).reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        cam = self.camera_frame(tcp)
        local = np.c_[normalised, np.ones(len(normalised))]
        directions = local @ cam[:3, :3].T
        return cam[:3, 3], directions / np.linalg.norm(directions, axis=1, keepdims=True)

    def to_plane(self, pixels, tcp: np.ndarray, point, normal=UP) -> np.ndarray:
        """Where the rays through ``pixels`` meet the plane through ``point`` with ``normal`` (N x 3)."""
        origin, directions = self.rays(pixels, tcp)
        normal = np.asarray(normal, float)
        along = (np.asarray(point, float) - origin) @ normal / (directions @ normal)
        return origin + directions * along[:, None]

    def table_homography(self, tcp: np.ndarray, z: float, origin_xy, mm_per_px: float) -> np.ndarray:
        """3x3 map from an undistorted photo's pixels to a top-down picture of the plane at height
        ``z``: picture pixel (c, r) is base (origin_x + c * mm_per_px, origin_y + r * mm_per_px)."""
        ox, oy = origin_xy
        plane_to_base = np.array([[mm_per_px, 0.0, ox], [0.0, mm_per_px, oy], [0.0, 0.0, 1.0]])
        cam = np.linalg.inv(self.camera_frame(tcp))  # base -> camera
        # a plane point (X, Y, z, 1) in the camera: R[:, 0] X + R[:, 1] Y + (R[:, 2] z + t)
        M = np.c_[cam[:3, 0], cam[:3, 1], cam[:3, 2] * z + cam[:3, 3]]
        base_to_pixel = self.K @ M
        return np.linalg.inv(base_to_pixel @ plane_to_base)

    def undistort(self, photo: np.ndarray) -> np.ndarray:
        return photo if not self.dist.any() else cv2.undistort(photo, self.K, self.dist)

    def toml_fields(self) -> str:
        """The ``[calibration]`` lines of this model."""
        rows = ", ".join("[" + ", ".join(f"{v:.9g}" for v in row) + "]" for row in self.K)
        hand_eye = ", ".join(f"{v:.9g}" for v in matrix_to_pose(self.hand_eye))
        return (f"camera_matrix = [{rows}]\ndistortion = [{', '.join(f'{v:.9g}' for v in self.dist.ravel())}]\n"
                f"hand_eye = [{hand_eye}]\n")
