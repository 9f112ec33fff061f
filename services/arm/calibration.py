"""The camera's calibration, two ways.

- The paper's camera-to-base transform: B = T C with C = [u, v, 1] pixel points and B = [x, y, 1]
  base points; T = B C^-1 from three pairs, least squares beyond three, with the residual in mm.
  ``calibrate_on_twin`` places coloured marks at known points of the rack plane in the twin,
  photographs them from the photo pose, finds them in the photo, and fits T. One plane's affine
  map cannot hold for the rack's two depths, nor for the table.
- A camera model from photos of a ChArUco board taken at several arm poses (``calibrate_board``):
  the intrinsics (camera matrix, distortion) from the board's corners, the hand-eye transform
  (the camera in the TCP frame) from the board's pose in each photo and the TCP pose it was
  taken at; then pixels map to any known plane through the model (``services/core/camera_model.py``).
  ``residuals`` measures it where the cell uses it: marks at known points of the deal area
  (photographed from the overview pose) and of the rack (from the photo pose).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from typing import Callable

import cv2
import numpy as np

from services.core.camera_model import CameraModel
from services.core.cell import Geometry
from services.core.errors import BadRequest
from services.core.poses import matrix_to_pose, pose_to_matrix, rot_x, rot_z

# BGR colours of the marks, told apart in the photo by hue
MARK_COLOURS = ((0, 0, 255), (0, 255, 0), (255, 0, 0), (0, 255, 255), (255, 0, 255), (255, 255, 0))
MARK_SLOTS = (0, 5, 6, 12, 3, 9)


@dataclass(frozen=True)
class Calibration:
    T: np.ndarray  # 3x3
    residual_mm: float  # RMS over the points (0 for three points)
    max_residual_mm: float
    points: int

    @classmethod
    def from_config(cls, c) -> "Calibration | None":
        """The affine map a ``[calibration]`` table holds, if any."""
        if not c.camera_to_base:
            return None
        return cls(np.array(c.camera_to_base, float), c.residual_mm or 0.0, c.residual_mm or 0.0, c.points)

    def to_base(self, pixels) -> np.ndarray:
        pixels = np.asarray(pixels, float).reshape(-1, 2)
        return (np.c_[pixels, np.ones(len(pixels))] @ self.T.T)[:, :2]

    def toml(self) -> str:
        rows = ", ".join("[" + ", ".join(f"{v:.9g}" for v in row) + "]" for row in self.T)
        return (f"[calibration]\ncamera_to_base = [{rows}]\nresidual_mm = {self.residual_mm:.4f}\n"
                f"points = {self.points}\n")


def fit(pixels, base) -> Calibration:
    """T from point pairs; three give the exact inverse, more a least-squares fit."""
    C = np.c_[np.asarray(pixels, float).reshape(-1, 2), np.ones(len(pixels))]
    B = np.asarray(base, float).reshape(-1, 2)
    if len(C) < 3:
        raise BadRequest(f"the camera-to-base transform needs at least 3 point pairs, got {len(C)}")
    if np.linalg.matrix_rank(C) < 3:
        raise BadRequest("the calibration points are collinear: choose three that span the rack")
    if len(C) == 3:
        top = B.T @ np.linalg.inv(C.T)  # B = T C, columns are points
    else:
        top = np.linalg.lstsq(C, B, rcond=None)[0].T
    T = np.vstack([top, [0.0, 0.0, 1.0]])
    errors = np.linalg.norm((C @ T.T)[:, :2] - B, axis=1)
    return Calibration(T, float(np.sqrt(np.mean(errors ** 2))), float(errors.max()), len(C))


def find_marks(photo: np.ndarray) -> list[np.ndarray | None]:
    """Centroid of each coloured mark (None where a mark is not seen)."""
    found = []
    for colour in MARK_COLOURS:
        target = np.array(colour, np.int16)
        # the renderer shades colours: match on the colour's direction, not its exact value
        distance = np.abs(photo.astype(np.int16) * (255 / np.maximum(photo.max(2, keepdims=True), 1)) - target).max(2)
        mask = ((distance < 60) & (photo.max(2) > 60)).astype(np.uint8)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask)
        if n < 2:
            found.append(None)
            continue
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        found.append(centroids[biggest] if stats[biggest, cv2.CC_STAT_AREA] > 20 else None)
    return found


def calibrate_on_twin(config) -> tuple[Calibration, np.ndarray, np.ndarray]:
    """Marks at known rack points, one photo from the photo pose, the fit. Returns the
    calibration, the pixel points and the base points."""
    from sim.twin import Twin

    twin = Twin(config)
    try:
        g = twin.geometry
        points = []
        for slot, colour in zip(MARK_SLOTS, MARK_COLOURS):
            T = g.slot_card(slot).copy()
            T[:3, 3] += T[:3, 2] * 1.0  # just in front of the rack
            twin.add_mark(T, colour)
            points.append(T[:3, 3])
        photo = twin.render(g.camera_at_photo)
    finally:
        twin.close()
    found = find_marks(photo)
    pairs = [(p, b) for p, b in zip(found, points) if p is not None]
    if len(pairs) < 3:
        raise BadRequest(f"only {len(pairs)} calibration marks were found in the photo")
    pixels = np.array([p for p, _ in pairs])
    base = np.array([b[:2] for _, b in pairs])
    return fit(pixels, base), pixels, base


def write_calibration(path: Path, calibration: Calibration | None, board: "BoardCalibration | None" = None) -> Path:
    """Put the ``[calibration]`` table into a cell config file (replacing one already there)."""
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    text = re.sub(r"(?ms)^\[calibration\]\n.*?(?=^\[|\Z)", "", text).rstrip()
    table = "[calibration]\n" + (calibration.toml().removeprefix("[calibration]\n") if calibration else "")
    path.write_text((text + "\n\n" if text else "") + table + (board.toml() if board else ""))
    return path


# --- the ChArUco board ------------------------------------------------------------------------
BOARD_SQUARES = (9, 7)  # columns, rows
BOARD_SQUARE_MM = 24.0
BOARD_MARKER_MM = 18.0
BOARD_DICTIONARY = cv2.aruco.DICT_5X5_100
BOARD_PX_PER_MM = 8
MIN_CORNERS = 12  # a photo showing fewer of the board's inner corners is not used


def charuco_board() -> cv2.aruco.CharucoBoard:
    return cv2.aruco.CharucoBoard(BOARD_SQUARES, BOARD_SQUARE_MM, BOARD_MARKER_MM,
                                  cv2.aruco.getPredefinedDictionary(BOARD_DICTIONARY))


def board_size_mm() -> tuple[float, float]:
    return BOARD_SQUARES[0] * BOARD_SQUARE_MM, BOARD_SQUARES[1] * BOARD_SQUARE_MM


def board_image() -> np.ndarray:
    """The board to print (grey), BOARD_PX_PER_MM pixels a millimetre, no margin."""
    w, h = board_size_mm()
    return charuco_board().generateImage((int(w * BOARD_PX_PER_MM), int(h * BOARD_PX_PER_MM)))


def find_board(photo: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The board's inner corners seen in ``photo``: (board points N x 3 mm, pixels N x 2), or None
    when fewer than MIN_CORNERS are found."""
    gray = cv2.cvtColor(photo, cv2.COLOR_BGR2GRAY) if photo.ndim == 3 else photo
    board = charuco_board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    objects, pixels = board.matchImagePoints(corners, ids)
    return objects.reshape(-1, 3), pixels.reshape(-1, 2)


@dataclass(frozen=True)
class BoardView:
    tcp: np.ndarray  # 4x4, the TCP pose the photo was taken at (what the arm reported)
    photo: np.ndarray


@dataclass(frozen=True)
class BoardCalibration:
    model: CameraModel
    views: int  # photos that showed the board
    reprojection_px: float  # RMS over every corner of every view
    board_in_base: np.ndarray  # 4x4, the board's frame in the base frame (mean over the views)
    residual_deal_mm: float | None = None
    residual_rack_mm: float | None = None

    def toml(self) -> str:
        lines = self.model.toml_fields() + f"board_views = {self.views}\nreprojection_px = {self.reprojection_px:.4f}\n"
        for name in ("residual_deal_mm", "residual_rack_mm"):
            if getattr(self, name) is not None:
                lines += f"{name} = {getattr(self, name):.4f}\n"
        return lines


def calibrate_board(views: list[BoardView]) -> BoardCalibration:
    """Intrinsics from the board's corners in every photo, then the hand-eye transform from the
    board's pose in each photo and the TCP pose it was taken at (OpenCV's calibrateHandEye, Park)."""
    found = [(view, find_board(view.photo)) for view in views]
    found = [(view, f) for view, f in found if f is not None]
    if len(found) < 4:
        raise BadRequest(f"the board was found in {len(found)} of {len(views)} photos: at least 4 are needed")
    h, w = found[0][0].photo.shape[:2]
    objects = [f[0].astype(np.float32) for _, f in found]
    pixels = [f[1].astype(np.float32) for _, f in found]
    error, K, dist, rvecs, tvecs = cv2.calibrateCamera(objects, pixels, (w, h), None, None, flags=cv2.CALIB_FIX_K3)
    R_tcp = [view.tcp[:3, :3] for view, _ in found]
    t_tcp = [view.tcp[:3, 3] for view, _ in found]
    R_board = [cv2.Rodrigues(r)[0] for r in rvecs]
    R, t = cv2.calibrateHandEye(R_tcp, t_tcp, R_board, [v.ravel() for v in tvecs], method=cv2.CALIB_HAND_EYE_PARK)
    hand_eye = np.eye(4)
    hand_eye[:3, :3], hand_eye[:3, 3] = R, t.ravel()
    boards = []
    for (view, _), Rb, tb in zip(found, R_board, tvecs):
        cam_board = np.eye(4)
        cam_board[:3, :3], cam_board[:3, 3] = Rb, tb.ravel()
        boards.append(view.tcp @ hand_eye @ cam_board)
    tcps = [view.tcp for view, _ in found]
    K, dist, hand_eye, board, error = _refine(K, dist.ravel()[:4], hand_eye, _mean_pose(boards), tcps, objects, pixels)
    return BoardCalibration(CameraModel(K, dist, hand_eye, (w, h), "calibrated"), len(found), error, board)


def _refine(K, dist, hand_eye, board, tcps, objects, pixels, iterations: int = 30):
    """Every parameter at once, the board held still on the table (Levenberg-Marquardt over the
    reprojection error of every corner): the intrinsics, the hand-eye transform, the board's pose."""
    def unpack(p):
        K = np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
        return K, np.r_[p[4:8], 0.0], _from_vector(p[8:14]), _from_vector(p[14:20])

    def residual(p):
        K, dist, X, B = unpack(p)
        out = []
        for tcp, obj, pix in zip(tcps, objects, pixels):
            cam_board = np.linalg.inv(tcp @ X) @ B
            rvec, _ = cv2.Rodrigues(cam_board[:3, :3])
            projected, _ = cv2.projectPoints(obj.astype(float), rvec, cam_board[:3, 3], K, dist)
            out.append((projected.reshape(-1, 2) - pix).ravel())
        return np.concatenate(out)

    p = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist, _to_vector(hand_eye), _to_vector(board)]
    steps = np.r_[[0.1] * 4, [1e-5] * 4, [1e-5] * 3, [1e-3] * 3, [1e-5] * 3, [1e-3] * 3]
    r, damping = residual(p), 1e-3
    for _ in range(iterations):
        J = np.stack([(residual(p + np.eye(len(p))[i] * steps[i]) - r) / steps[i] for i in range(len(p))], 1)
        A, g = J.T @ J, J.T @ r
        while damping < 1e8:
            candidate = p - np.linalg.solve(A + damping * np.diag(np.diag(A)), g)
            rc = residual(candidate)
            if rc @ rc < r @ r:
                p, r, damping = candidate, rc, damping / 3
                break
            damping *= 4
        else:
            break
    K, dist, X, B = unpack(p)
    return K, dist, X, B, float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2))


def _to_vector(T: np.ndarray) -> np.ndarray:
    return np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]]


def _from_vector(v: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(np.asarray(v[:3], float))[0], v[3:]
    return T


def _mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    out = np.eye(4)
    u, _, vt = np.linalg.svd(sum(p[:3, :3] for p in poses))
    out[:3, :3] = u @ vt
    out[:3, 3] = np.mean([p[:3, 3] for p in poses], axis=0)
    return out


def board_view_poses(g: Geometry, centre, distance_mm: float = 380.0) -> list[np.ndarray]:
    """TCP poses photographing a board lying at ``centre`` on the table: straight down and tilted
    up to 28 degrees from eight sides, the camera turned about its axis between them."""
    model_mount = pose_to_matrix(g.config.camera_mount)
    poses = []
    views = [(0, 0, 0, 0, 0), (0, 0, 35, 0, 0), (16, 0, -20, 0, 0), (16, 90, 10, 0, 0), (16, 180, 25, 0, 0),
             (16, 270, -30, 0, 0), (28, 45, 0, 0, 0), (28, 135, 40, 0, 0), (28, 225, -15, 0, 0),
             (28, 315, 20, 0, 0), (22, 20, 60, 0, 0), (22, 200, -50, 0, 0)]
    # and the board near each edge and corner of the picture (where the lens distorts most)
    views += [(8, 60 * k, 15 * k, sx, sy) for k, (sx, sy) in enumerate(
        ((1, 1), (-1, 1), (1, -1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1)))]
    for k, (tilt, azimuth, roll, sx, sy) in enumerate(views):
        d = distance_mm * (1.0 + 0.08 * (k % 3 - 1))
        camera = np.eye(4)
        # looking down (camera z = -base z), tilted towards the board from ``azimuth``
        camera[:3, :3] = rot_z(np.radians(azimuth)) @ rot_x(np.radians(tilt)) @ rot_z(np.radians(roll)) @ np.diag([1.0, -1.0, -1.0])
        aim = camera[:3, :3] @ np.array([sx * 0.32 * d, sy * 0.22 * d, 0.0])  # the board off the picture's centre
        camera[:3, 3] = np.asarray(centre, float) - camera[:3, 2] * d - aim
        poses.append(camera @ np.linalg.inv(model_mount))
    return poses


def residuals(model: CameraModel, shots: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Distances (mm) between known points and their pixels mapped through ``model`` onto their
    planes; each shot is (TCP 4x4, pixels N x 2, points N x 3, plane normals N x 3)."""
    errors = []
    for tcp, pixels, points, normals in shots:
        for pixel, point, normal in zip(pixels, points, normals):
            mapped = model.to_plane([pixel], tcp, point, normal)[0]
            errors.append(np.linalg.norm(mapped - point))
    return np.array(errors)


def rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(errors))))


@dataclass(frozen=True)
class TwinBoardResult:
    board: BoardCalibration
    nominal_deal_mm: float  # the config's drawing of the camera, for comparison
    nominal_rack_mm: float
    affine: Calibration  # the paper's map, for comparison
    affine_rack_mm: float  # its residual on the rack marks at both depths


def calibrate_board_on_twin(config) -> TwinBoardResult:
    """The board on the twin's table at the deal area, photographed at ``board_view_poses`` by the
    eye-in-hand camera, the model fitted; then its residuals on marks at the deal area (from the
    overview pose) and at the rack (from the photo pose), beside the nominal model's and the affine map's."""
    from sim.twin import Twin
    from .kinematics import Tool, inverse

    twin = Twin(config)
    try:
        g = twin.geometry
        tool = Tool(config.cell.tool)
        board_pose = np.eye(4)
        board_pose[:3, 3] = (*config.cell.deal_centre, config.cell.table_z + 0.1)
        sheet = twin.add_board(board_pose, cv2.cvtColor(board_image(), cv2.COLOR_GRAY2BGR), board_size_mm())
        move = _move(twin, tool, inverse)
        views = take_board_views(board_view_poses(g, board_pose[:3, 3]), move, twin.render)
        twin.remove(sheet)
        board = calibrate_board(views)
        shots = mark_shots(twin, lambda tcp: _reached(move(tcp)))
    finally:
        twin.close()
    errors = {area: residuals(board.model, [s for a, s in shots if a == area]) for area in ("deal", "rack")}
    nominal = CameraModel.nominal(config)
    nominal_errors = {area: residuals(nominal, [s for a, s in shots if a == area]) for area in ("deal", "rack")}
    rack = [s for a, s in shots if a == "rack"]
    affine = fit(np.concatenate([s[1] for s in rack]), np.concatenate([s[2][:, :2] for s in rack]))
    board = BoardCalibration(board.model, board.views, board.reprojection_px, board.board_in_base,
                             rms(errors["deal"]), rms(errors["rack"]))
    return TwinBoardResult(board, rms(nominal_errors["deal"]), rms(nominal_errors["rack"]), affine, affine.residual_mm)


def take_board_views(poses: list[np.ndarray], move: Callable[[np.ndarray], np.ndarray | None],
                     capture: Callable[[], np.ndarray]) -> list[BoardView]:
    """A photo at each of ``poses`` the arm reaches: ``move`` goes there and returns the TCP pose
    the arm reports (None where it cannot), ``capture`` takes the photo."""
    views = []
    for tcp in poses:
        reached = move(tcp)
        if reached is not None:
            views.append(BoardView(reached, capture()))
    return views


def _reached(tcp: np.ndarray | None) -> np.ndarray:
    if tcp is None:
        raise BadRequest("a calibration pose is out of the arm's reach")
    return tcp


def _move(twin, tool, inverse) -> Callable[[np.ndarray], np.ndarray | None]:
    def move(tcp: np.ndarray) -> np.ndarray | None:
        joints = inverse(matrix_to_pose(tcp), twin.joints, tool)
        if joints is None:
            return None
        twin.set_joints(joints)
        return twin.tcp
    return move


def mark_shots(twin, move: Callable[[np.ndarray], np.ndarray]) -> list[tuple[str, tuple]]:
    """Coloured marks at known points, photographed where the cell looks at them: a grid over the
    deal area from the overview pose, and every rack slot (both depths) from the photo pose.
    Returns ("deal" | "rack", (TCP, pixels, points, normals)) per photo, marks not seen left out."""
    g, cell = twin.geometry, twin.config.cell
    (cx, cy), (w, h) = cell.deal_centre, cell.deal_size
    deal_points = [(cx + fx * w / 2, cy + fy * h / 2) for fx, fy in
                   ((-0.9, -0.9), (0.9, -0.9), (0.9, 0.9), (-0.9, 0.9), (0, 0), (-0.45, 0.3),
                    (0.45, -0.3), (0, 0.85), (0, -0.85), (-0.9, 0), (0.9, 0), (0.45, 0.55))]
    deal = []
    for x, y in deal_points:
        T = np.eye(4)
        T[:3, 3] = (x, y, cell.table_z + 0.5)
        deal.append((T, T[:3, 3] + (0, 0, 0.5), np.array([0.0, 0.0, 1.0])))
    rack = []
    for slot in range(13):
        T = g.slot_card(slot).copy()
        T[:3, 3] += T[:3, 2] * 1.0  # just in front of the card's face
        rack.append((T, T[:3, 3] + T[:3, 2] * 0.5, T[:3, 2].copy()))
    out = []
    for area, marks, pose in (("deal", deal, pose_to_matrix(cell.overview_pose)), ("rack", rack, pose_to_matrix(cell.photo_pose))):
        tcp = move(pose)
        for start in range(0, len(marks), len(MARK_COLOURS)):
            batch = marks[start:start + len(MARK_COLOURS)]
            bodies = [twin.add_mark(T, colour, 3.0) for (T, _, _), colour in zip(batch, MARK_COLOURS)]
            found = find_marks(twin.render())
            for body in bodies:
                twin.remove(body)
            seen = [(p, point, normal) for p, (_, point, normal) in zip(found, batch) if p is not None]
            out.append((area, (tcp, np.array([s[0] for s in seen]), np.array([s[1] for s in seen]),
                               np.array([s[2] for s in seen]))))
    return out
