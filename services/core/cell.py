"""The cell's geometry as poses: get-card box, rack slots, play places, the camera at the
photo pose, and the projection of each slot's visible corner index into the photo.

Pure geometry from the config; the arm's skills, the twin and the detector all use it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .poses import pose_to_matrix
from .config import GeometryConfig, Intrinsics

CARD_W, CARD_H, CARD_T = 63.0, 88.0, 0.3  # mm
PLACES = ("front", "middle", "back")
PLACE_SIZES = {"front": 3, "middle": 5, "back": 5}
# The top-left corner index's centre in card coordinates (mm from the card centre, +y = top edge).
INDEX_CENTRE = (-CARD_W / 2 + 6.5, CARD_H / 2 - 9.5)
DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing down, tool x along base x
# offsets from the photo pose (mm, deg) for another look when a photo cannot be read
NUDGES = ([0, 0, 0, 0, 0, 0], [6, -6, 0, 0, 0, 0], [-6, 6, 0, 0, 0, 0], [0, 0, 8, 0, 0, 0], [4, 4, -5, 0, 0, 1])


def face_down(x: float, y: float, yaw_deg: float, z: float) -> np.ndarray:
    """Pose (4x4) of a card lying face down, its x axis (the width) at ``yaw_deg`` in the base frame."""
    yaw = math.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]) @ DOWN
    T[:3, 3] = (x, y, z)
    return T


def card_outline(x: float, y: float, yaw_deg: float) -> np.ndarray:
    """[4, 2]: the corners (mm, base x, y) of a card lying flat at (x, y) turned ``yaw_deg``."""
    yaw = math.radians(yaw_deg)
    u, v = np.array([math.cos(yaw), math.sin(yaw)]) * CARD_W / 2, np.array([-math.sin(yaw), math.cos(yaw)]) * CARD_H / 2
    return np.array([(x, y) - u - v, (x, y) + u - v, (x, y) + u + v, (x, y) - u + v])


@dataclass(frozen=True)
class Geometry:
    config: GeometryConfig

    # --- frames --------------------------------------------------------------------------
    @cached_property
    def tool(self) -> np.ndarray:
        return pose_to_matrix(self.config.tool)

    @cached_property
    def camera_at_photo(self) -> np.ndarray:
        """The camera frame (x right, y down, z forward) when the TCP is at the photo pose."""
        return pose_to_matrix(self.config.photo_pose) @ pose_to_matrix(self.config.camera_mount)

    def camera_frame(self, tcp: np.ndarray) -> np.ndarray:
        return tcp @ pose_to_matrix(self.config.camera_mount)

    # --- the rack ------------------------------------------------------------------------
    def slot_row(self, slot: int) -> tuple[int, int]:
        """(row, position in row) of a rack slot."""
        first = self.config.rack_rows[0]
        return (0, slot) if slot < first else (1, slot - first)

    def slot_card(self, slot: int) -> np.ndarray:
        """Pose (4x4) of a card resting in ``slot``: face towards the photo camera, top edge up."""
        if not 0 <= slot < 13:
            raise ValueError(f"slot {slot} is not a rack slot 0..12")
        row, i = self.slot_row(slot)
        n = self.config.rack_rows[row]
        cam = self.camera_at_photo
        local = np.array([(i - (n - 1) / 2) * self.config.rack_pitch_mm, self.config.rack_row_y_mm[row],
                          self.config.rack_distance_mm + self.config.rack_row_z_mm[row]])
        T = np.eye(4)
        T[:3, :3] = cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # card x = image right, y = image up, z = to camera
        T[:3, 3] = cam[:3, :3] @ local + cam[:3, 3]
        return T

    def slot_touch(self, slot: int) -> np.ndarray:
        """TCP pose touching the card in ``slot`` on its upper half, perpendicular to it."""
        card = self.slot_card(slot)
        T = np.eye(4)
        T[:3, :3] = card[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # tool z into the card, as the camera looks
        T[:3, 3] = card[:3, :3] @ np.array([0.0, CARD_H * 0.18, CARD_T / 2]) + card[:3, 3]
        return T

    # --- the box and the play area --------------------------------------------------------
    def box_card(self, height_index: int) -> np.ndarray:
        """Pose of the card ``height_index`` cards up the stack in the get-card box (face down)."""
        x, y = self.config.box_xy
        return face_down(x, y, self.config.box_yaw_deg, self.config.table_z + (height_index + 0.5) * CARD_T)

    def box_touch(self, cards_in_box: int) -> np.ndarray:
        """TCP pose touching the top card of a stack of ``cards_in_box``."""
        T = self.box_card(cards_in_box - 1).copy()  # a face-down card: its z already points down
        T[2, 3] += CARD_T / 2
        return T

    def loose_touch(self, x: float, y: float, yaw_deg: float) -> np.ndarray:
        """TCP pose pressing on a loose card at (x, y) in the deal area, the wrist turned to its
        ``yaw_deg`` (or half a turn from it, whichever is nearer the box's: a card's back is the
        same either way round); the ball gives on a pile, so it aims at a single card's top."""
        box = self.config.box_yaw_deg
        yaw = box + (yaw_deg - box + 90) % 180 - 90
        return face_down(x, y, yaw, self.config.table_z + CARD_T)

    def in_deal_area(self, outline: np.ndarray) -> bool:
        (cx, cy), (w, h) = self.config.deal_centre, self.config.deal_size
        return bool(np.all(np.abs(np.asarray(outline) - (cx, cy)) <= (w / 2, h / 2)))

    def place_card(self, place: str, index: int) -> np.ndarray:
        """Pose of card ``index`` of a hand on the table, face up."""
        if place not in PLACE_SIZES:
            raise ValueError(f"place {place!r} is not one of {', '.join(PLACES)}")
        if not 0 <= index < PLACE_SIZES[place]:
            raise ValueError(f"index {index} is outside the {place}'s 0..{PLACE_SIZES[place] - 1}")
        x, y = self.config.play_xy[place]
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # top edge towards -x
        T[:3, 3] = (x, y - index * self.config.play_pitch_mm, self.config.table_z + CARD_T / 2)
        return T

    def place_touch(self, place: str, index: int) -> np.ndarray:
        """TCP pose releasing card ``index`` of a hand onto its place (tool z down)."""
        T = np.eye(4)
        T[:3, :3] = DOWN
        T[:3, 3] = self.place_card(place, index)[:3, 3] + (0, 0, CARD_T)
        return T

    # --- the photo ------------------------------------------------------------------------
    def project(self, points: np.ndarray, intrinsics: Intrinsics, camera: np.ndarray | None = None) -> np.ndarray:
        """Pixel coordinates of base-frame points seen by the camera (default: at the photo pose)."""
        cam = self.camera_at_photo if camera is None else camera
        local = (np.asarray(points, float) - cam[:3, 3]) @ cam[:3, :3]
        f = intrinsics.height / 2 / math.tan(math.radians(intrinsics.fov_y_deg) / 2)
        return np.stack([intrinsics.width / 2 + f * local[:, 0] / local[:, 2],
                         intrinsics.height / 2 + f * local[:, 1] / local[:, 2]], -1)

    def slot_index_pixels(self, intrinsics: Intrinsics, centre_mm=INDEX_CENTRE) -> np.ndarray:
        """[13, 2]: where each slot's visible (upper-left) corner index appears in the photo, its
        centre at ``centre_mm`` (x, y in the card's frame; default the nominal index's)."""
        points = [self.slot_card(s)[:3, :3] @ np.array([*centre_mm[:2], 0.0]) + self.slot_card(s)[:3, 3]
                  for s in range(13)]
        return self.project(np.array(points), intrinsics)

    def index_bands(self, intrinsics: Intrinsics, margin_px: float = 0.0) -> list[tuple[float, float]]:
        """The y-bands of the visible corner indices, one per rack row, for the detector's filter."""
        pixels = self.slot_index_pixels(intrinsics)
        margin = margin_px or intrinsics.height * 0.04
        bands = []
        first = self.config.rack_rows[0]
        for rows in (pixels[:first], pixels[first:]):
            bands.append((float(rows[:, 1].min() - margin), float(rows[:, 1].max() + margin)))
        return bands

