"""The PyBullet twin of the cell: the TM5-900, the table, the get-card box, the card rack, the
play area, 13 textured cards, the suction-ball sucker, and the eye-in-hand camera.

Resting cards are static at computed poses; only the carried card moves (kinematically attached
to the cup). The twin owns its physics client (no global state) and a seeded RNG.
"""
from __future__ import annotations

import functools
import json
import math
import os
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.arm.kinematics import forward
from services.core.cards import Card, full_deck, parse_card
from services.core.cell import CARD_H, CARD_T, CARD_W, PLACE_SIZES, Geometry, card_outline, face_down
from services.core.config import CellConfig, DealKind, Intrinsics
from services.core.errors import BadRequest, ConfigError
from services.core.decks import Deck, resolve_deck
from .quiet import native_output_silenced
from .urdf import write_urdf

with native_output_silenced():  # pybullet prints its build time on import
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

CONTACT_MM = 1.5  # the cup "touches" a card within this distance of its surface
LAND_MM = 40.0  # a released card lands in a slot or place whose pose is this close
SQUASH_MM = 8.0  # how far the suction ball gives when pressed onto a pile of loose cards
MISHAPS = {"double_pick": "the next pick of a loose card takes the card under it too",
           "drop": "the next card carried off the deal area slips off the cup there"}


@dataclass
class CardState:
    where: str  # box | deal (loose in the deal area, face down) | rack | cup | play | table
    pose: np.ndarray  # 4x4, mm
    slot: int | None = None
    place: str | None = None
    index: int | None = None  # the height in the box; in the deal area, the cards under it (its level)

    def to_json(self) -> dict:
        out = {"where": self.where}
        if self.where in ("rack",):
            out["slot"] = self.slot
        if self.where == "play":
            out["place"], out["index"] = self.place, self.index
        if self.where == "box":
            out["index"] = self.index
        if self.where in ("deal", "table"):
            out["x"], out["y"] = round(float(self.pose[0, 3]), 2), round(float(self.pose[1, 3]), 2)
        if self.where == "deal":
            out["yaw_deg"] = round(math.degrees(math.atan2(self.pose[1, 0], self.pose[0, 0])), 2)
            out["level"] = self.index
        return out


def scatter(rng: np.random.Generator, centre, size, count: int = 13) -> list[tuple[float, float, float]]:
    """Where a dealer's ``count`` cards fall in the deal area: (x, y, yaw deg), each card wholly
    inside, any rotation; later cards fall on earlier ones where they meet."""
    out = []
    for _ in range(count):
        yaw = rng.uniform(0.0, 360.0)
        c, s = abs(math.cos(math.radians(yaw))), abs(math.sin(math.radians(yaw)))
        half = np.array([c * CARD_W + s * CARD_H, s * CARD_W + c * CARD_H]) / 2
        lo, hi = np.asarray(centre) - np.asarray(size) / 2 + half, np.asarray(centre) + np.asarray(size) / 2 - half
        x, y = rng.uniform(lo, hi)
        out.append((float(x), float(y), float(yaw)))
    return out


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    area, _ = cv2.intersectConvexConvex(a.astype(np.float32), b.astype(np.float32))
    return area > 1.0  # mm^2


def _quaternion(R: np.ndarray) -> list[float]:
    """[x, y, z, w] of a rotation matrix, from its largest component (exact at half turns too,
    where the signs of the others cannot come from the antisymmetric part alone)."""
    m = np.asarray(R, float)
    w2, x2, y2, z2 = (1 + m[0, 0] + m[1, 1] + m[2, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2],
                      1 - m[0, 0] + m[1, 1] - m[2, 2], 1 - m[0, 0] - m[1, 1] + m[2, 2])
    k = int(np.argmax([w2, x2, y2, z2]))
    r = math.sqrt(max((w2, x2, y2, z2)[k], 0.0)) * 2  # 4 times the largest component
    if k == 0:
        q = [(m[2, 1] - m[1, 2]) / r, (m[0, 2] - m[2, 0]) / r, (m[1, 0] - m[0, 1]) / r, r / 4]
    elif k == 1:
        q = [r / 4, (m[0, 1] + m[1, 0]) / r, (m[0, 2] + m[2, 0]) / r, (m[2, 1] - m[1, 2]) / r]
    elif k == 2:
        q = [(m[0, 1] + m[1, 0]) / r, r / 4, (m[1, 2] + m[2, 1]) / r, (m[0, 2] - m[2, 0]) / r]
    else:
        q = [(m[0, 2] + m[2, 0]) / r, (m[1, 2] + m[2, 1]) / r, r / 4, (m[1, 0] - m[0, 1]) / r]
    return q


# TinyRenderer never finishes a frame (holding the GIL: nothing else in the process runs, not even
# pytest-timeout) with a card's corner in the camera's own plane: a stream preview taken as the cup
# left slot 12 had six cards 0.1 mm from it; 0.5 mm either way rendered in 30 ms
PLANE_CLEARANCE_MM = 0.5
_CARD_CORNERS = np.array([[x, y, z, 1.0] for x in (-CARD_W / 2, CARD_W / 2) for y in (-CARD_H / 2, CARD_H / 2)
                          for z in (-CARD_T / 2, CARD_T / 2)])


def _clear_of_planes(camera: np.ndarray, card_poses: list[np.ndarray]) -> np.ndarray:
    """``camera`` (4x4, mm), moved back along its axis by twice PLANE_CLEARANCE_MM if a card's
    corner lies within it of the camera's plane (depth 0)."""
    if not card_poses:
        return camera
    corners = np.einsum("nij,kj->nki", np.asarray(card_poses), _CARD_CORNERS)[..., :3].reshape(-1, 3)
    depth = (corners - camera[:3, 3]) @ camera[:3, 2]
    if np.abs(depth).min() >= PLANE_CLEARANCE_MM:
        return camera
    moved = camera.copy()
    moved[:3, 3] -= 2 * PLANE_CLEARANCE_MM * camera[:3, 2]
    return moved


def _card_obj(path: Path) -> Path:
    """A card as two quads: +z shows the left half of the atlas (face), -z the right (back)."""
    w, h, t = CARD_W / 2000, CARD_H / 2000, CARD_T / 2000
    path.write_text(
        f"v {-w} {-h} {t}\nv {w} {-h} {t}\nv {w} {h} {t}\nv {-w} {h} {t}\n"
        f"v {-w} {-h} {-t}\nv {w} {-h} {-t}\nv {w} {h} {-t}\nv {-w} {h} {-t}\n"
        "vt 0 0\nvt 0.5 0\nvt 0.5 1\nvt 0 1\nvt 1 0\nvt 0.5 0\nvt 0.5 1\nvt 1 1\n"
        "vn 0 0 1\nvn 0 0 -1\n"
        "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
        "f 5/5/2 7/7/2 6/6/2\nf 5/5/2 8/8/2 7/7/2\n")
    return path


def _yaw(pose: np.ndarray) -> float:
    return math.degrees(math.atan2(pose[1, 0], pose[0, 0]))


def _pick_error(offset: np.ndarray) -> dict:
    """How far from its centre (mm) and how turned (deg, a card's back being the same turned half
    round) the cup took a loose card, from the card's pose in the TCP frame."""
    turned = math.degrees(math.atan2(offset[1, 0], offset[0, 0]))
    return {"offset_mm": round(float(np.hypot(*offset[:2, 3])), 3), "yaw_error_deg": round((turned + 90) % 180 - 90, 3)}


def world_path(config: CellConfig) -> Path:
    """``sim.world``, or beside the conductor's journal."""
    return Path(config.sim.world or f"{config.conductor.journal}.twin.json")


def _locked(method):
    """The twin is shared by the arm, the camera and its own Zenoh face, each on its own thread."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self.lock:
            return method(self, *args, **kwargs)
    return wrapper


class Twin:
    """The simulated cell. All lengths in mm at this interface (PyBullet works in metres)."""

    def __init__(self, config: CellConfig, world: Path | None = None):
        """``world``: a file the twin keeps its world in after every change, and starts from when it
        exists, so the world outlives the process that hosts the twin."""
        self.lock = threading.RLock()
        self.world = world
        self.config = config
        self.geometry = Geometry(config.cell)
        self.intrinsics: Intrinsics = config.camera.intrinsics
        self.rng = np.random.default_rng(config.sim.seed)
        self._dir = tempfile.TemporaryDirectory(prefix="poker-twin-")
        self.workdir = Path(self._dir.name)
        with native_output_silenced():
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
        self.joints = np.zeros(6)
        self.gripper_closed = False
        self.attached: Card | None = None
        self._attach_offset = np.eye(4)
        self.stuck: Card | None = None  # a second card stuck under the attached one (a double pick)
        self._stuck_offset = np.eye(4)
        self.mishaps: set[str] = set()  # armed for tests and benches (MISHAPS)
        self.cards: dict[Card, CardState] = {}
        self._bodies: dict[Card, int] = {}
        self._textures: dict[tuple[Card, str], int] = {}
        self.picks: dict[str, int] = {}  # how often each card was picked up, since its deal
        self.last_pick: dict | None = None  # how far off the cup took the last loose card (_pick_error)
        self._build_scene()
        self._card_mesh = _card_obj(self.workdir / "card.obj")
        self.restored = world is not None and world.exists()
        if self.restored:
            self._restore_file(world)

    # --- the scene ---------------------------------------------------------------------------
    def _box(self, centre_mm, half_mm, rgba, R=np.eye(3)) -> int:
        c = self.client
        vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[v / 1000 for v in half_mm], rgbaColor=rgba)
        return c.createMultiBody(0, -1, vis, [v / 1000 for v in centre_mm], _quaternion(R))

    def _build_scene(self) -> None:
        g, cell = self.geometry, self.config.cell
        z0 = cell.table_z
        self._box((300, 100, z0 - 10), (900, 900, 10), [0.15, 0.35, 0.2, 1])  # felt table
        bx, by = cell.box_xy
        for dx, dy, hx, hy in ((0, CARD_H / 2 + 4, CARD_W / 2 + 8, 4), (0, -CARD_H / 2 - 4, CARD_W / 2 + 8, 4),
                               (CARD_W / 2 + 4, 0, 4, CARD_H / 2), (-CARD_W / 2 - 4, 0, 4, CARD_H / 2)):
            self._box((bx + dx, by + dy, z0 + 6), (hx, hy, 6), [0.45, 0.3, 0.15, 1])
        for row in range(2):  # the rack: a back plate per row and the board hiding the lower indices
            first = 0 if row == 0 else cell.rack_rows[0]
            n = cell.rack_rows[row]
            mid = (g.slot_card(first)[:3, 3] + g.slot_card(first + n - 1)[:3, 3]) / 2
            R = g.slot_card(first)[:3, :3]
            half_w = (n - 1) * cell.rack_pitch_mm / 2 + CARD_W / 2 + 10
            back = mid - R[:, 2] * 4
            self._box(back, (half_w, CARD_H / 2 + 6, 2), [0.2, 0.2, 0.22, 1], R)
            h = CARD_H * cell.rack_board_fraction
            board = mid + R @ np.array([0.0, -CARD_H / 2 + h / 2 - 4, 4.0])
            self._box(board, (half_w, h / 2 + 4, 1.5), [0.75, 0.55, 0.3, 1], R)
        if cell.deal is DealKind.TABLE:  # the deal area's corners, marked with tape 12-16 mm outside it
            (cx, cy), (w, h) = cell.deal_centre, cell.deal_size
            for sx in (-1, 1):
                for sy in (-1, 1):
                    x, y = cx + sx * (w / 2 + 14), cy + sy * (h / 2 + 14)
                    self._box((x - sx * 10, y, z0 + 0.1), (12, 2, 0.1), [0.85, 0.85, 0.8, 1])
                    self._box((x, y - sy * 10, z0 + 0.1), (2, 12, 0.1), [0.85, 0.85, 0.8, 1])
        urdf = write_urdf(self.workdir / "tm5_900.urdf", cell.tool[2])
        self.robot = self.client.loadURDF(str(urdf), useFixedBase=True)

    def _texture(self, card: Card, deck: Deck) -> int:
        key = (card, deck.source)
        if key not in self._textures:
            face, back = deck.face(card), deck.back
            atlas = np.concatenate([face.image, back.image], 1).astype(np.float32)
            alpha = np.concatenate([face.alpha, back.alpha], 1).astype(np.float32)[..., None] / 255
            felt = np.array((40, 90, 50), np.float32)  # the rounded corners show the felt
            path = self.workdir / f"{card}-{len(self._textures)}.png"
            cv2.imwrite(str(path), (atlas * alpha + felt * (1 - alpha)).astype(np.uint8))
            self._textures[key] = self.client.loadTexture(str(path))
        return self._textures[key]

    # --- dealing -----------------------------------------------------------------------------
    @_locked
    def deal(self, cards: list[Card] | None = None, seed: int | None = None, deck: Deck | None = None) -> list[Card]:
        """Reset the cell (arm home, every card off the table) and stack 13 cards face down in the
        box, the last card of the list the top one; with ``cell.deal = "table"``, drop them face
        down anywhere in the deal area instead, in the list's order (``scatter``). The faces are
        ``deck``'s (default: the config's ``sim.deck``)."""
        rng = np.random.default_rng(seed) if seed is not None else self.rng
        if cards is None:
            cards = [full_deck()[int(i)] for i in rng.permutation(52)[:13]]
        if len(cards) != 13 or len(set(cards)) != 13:
            raise BadRequest("a deal is 13 distinct cards")
        for body in self._bodies.values():
            self.client.removeBody(body)
        self._bodies.clear()
        self.cards.clear()
        self.attached = self.stuck = None
        self.mishaps.clear()
        self.gripper_closed = False
        deck = deck or resolve_deck(self.config.sim.deck)
        vis = self.client.createVisualShape(pybullet.GEOM_MESH, fileName=str(self._card_mesh))
        self.picks = {}
        for k, card in enumerate(cards):
            body = self.client.createMultiBody(0, -1, vis, [0, 0, -1])
            self.client.changeVisualShape(body, -1, textureUniqueId=self._texture(card, deck), rgbaColor=[1, 1, 1, 1])
            self._bodies[card] = body
            self._set_card(card, CardState("box", self.geometry.box_card(k), index=k))
        if self.config.cell.deal is DealKind.TABLE:
            for card, (x, y, yaw) in zip(cards, scatter(rng, self.config.cell.deal_centre, self.config.cell.deal_size)):
                self._drop_loose(card, x, y, yaw)
        self._save()
        return list(cards)

    def _drop_loose(self, card: Card, x: float, y: float, yaw: float) -> CardState:
        """``card`` face down and flat at (x, y, yaw) on the table, on top of the loose cards it
        meets: in the deal area if it lies wholly inside it, else on the table."""
        outline = card_outline(x, y, yaw)
        under = [s.index for c, s in self.cards.items()
                 if c != card and s.where == "deal" and _overlap(outline, card_outline(*s.pose[:2, 3], _yaw(s.pose)))]
        level = 1 + max(under) if under else 0
        pose = face_down(x, y, yaw, self.config.cell.table_z + (level + 0.5) * CARD_T)
        state = CardState("deal", pose, index=level) if self.geometry.in_deal_area(outline) else CardState("table", pose)
        self._set_card(card, state)
        return state

    # --- a world that outlives the process ------------------------------------------------------
    def _save(self) -> None:
        if self.world is None:
            return
        cards = {str(c): {"where": s.where, "pose": s.pose.ravel().tolist(), "slot": s.slot, "place": s.place,
                          "index": s.index} for c, s in self.cards.items()}
        world = {"cards": cards, "joints": self.joints.tolist(), "gripper_closed": self.gripper_closed,
                 "attached": str(self.attached) if self.attached else None,
                 "attach_offset": self._attach_offset.ravel().tolist(), "picks": self.picks,
                 "stuck": str(self.stuck) if self.stuck else None, "stuck_offset": self._stuck_offset.ravel().tolist()}
        self.world.parent.mkdir(parents=True, exist_ok=True)
        partial = self.world.with_name(self.world.name + ".partial")
        partial.write_text(json.dumps(world))
        os.replace(partial, self.world)  # a killed process leaves the old world or the new, never half

    def _restore_file(self, path: Path) -> None:
        try:
            self._restore(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: the twin's kept world is unreadable ({type(exc).__name__}: {exc}); "
                              "remove the file to start with a fresh twin") from None

    def _restore(self, world: dict) -> None:
        cards = [parse_card(c) for c in world["cards"]]
        if cards:
            self.deal(cards)
        for card in cards:
            s = world["cards"][str(card)]
            pose = np.array(s["pose"], float).reshape(4, 4)
            self._set_card(card, CardState(s["where"], pose, s["slot"], s["place"], s["index"]))
        self.joints = np.array(world["joints"], float)
        self.gripper_closed = world["gripper_closed"]
        self.attached = parse_card(world["attached"]) if world["attached"] else None
        self._attach_offset = np.array(world["attach_offset"], float).reshape(4, 4)
        self.stuck = parse_card(world["stuck"]) if world.get("stuck") else None
        self._stuck_offset = np.array(world.get("stuck_offset", np.eye(4).ravel().tolist()), float).reshape(4, 4)
        self.picks = dict(world["picks"])
        self.set_joints(self.joints)

    @_locked
    def lay(self, card: Card, pose: np.ndarray) -> None:
        """Put a dealt card on the table at ``pose`` (face up when its z points up; for photos)."""
        self._set_card(card, CardState("table", pose))

    @_locked
    def fill_rack(self, cards: list[Card], rng: np.random.Generator | None = None) -> None:
        """Put dealt cards straight into rack slots 0.. (for photos, without moving the arm); with
        ``rng``, each card sits as a real one does: shifted up to 2 mm and turned up to 2 degrees."""
        for slot, card in enumerate(cards):
            pose = self.geometry.slot_card(slot)
            if rng is not None:
                a = math.radians(rng.uniform(-2, 2))
                local = np.eye(4)
                local[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
                local[:2, 3] = rng.uniform(-2, 2, 2)
                pose = pose @ local
            self._set_card(card, CardState("rack", pose, slot=slot))

    @_locked
    def hand(self, card: Card, slot: int | None = None, at: tuple[float, float, float] | None = None) -> dict:
        """A person's hand: ``card`` (taken off the sucker if it is there) into rack slot ``slot``,
        or laid face down at ``at`` (x, y, yaw deg) on the table. Returns where it lies."""
        if self.attached == card:
            self.attached, self.stuck = self.stuck, None
            self._attach_offset = self._stuck_offset
        if self.stuck == card:
            self.stuck = None
        if at is not None:
            state = self._drop_loose(card, *at)
        else:
            state = CardState("rack", self.geometry.slot_card(slot), slot=slot)
            self._set_card(card, state)
        self._save()
        return state.to_json()

    @_locked
    def arm_mishap(self, kind: str) -> None:
        """Make the next pick or carry go wrong as real ones do (tests and benches): MISHAPS."""
        if kind not in MISHAPS:
            raise BadRequest(f"mishap {kind!r}: expected one of {', '.join(MISHAPS)}")
        self.mishaps.add(kind)

    def _set_card(self, card: Card, state: CardState) -> None:
        self.cards[card] = state
        T = state.pose
        self.client.resetBasePositionAndOrientation(self._bodies[card], (T[:3, 3] / 1000).tolist(), _quaternion(T[:3, :3]))

    # --- the arm and the sucker ----------------------------------------------------------------
    @property
    def tcp(self) -> np.ndarray:
        return forward(self.joints) @ self.geometry.tool

    @_locked
    def set_joints(self, joints) -> None:
        self.joints = np.asarray(joints, float)
        for i, q in enumerate(np.radians(self.joints)):
            self.client.resetJointState(self.robot, i, q)
        if self.attached is not None:
            self._set_card(self.attached, CardState("cup", self.tcp @ self._attach_offset))
            if self.stuck is not None:
                self._set_card(self.stuck, CardState("cup", self.tcp @ self._stuck_offset))
            if "drop" in self.mishaps and not self._over_deal_area(self.tcp[:3, 3]):
                self.mishaps.discard("drop")
                card, self.attached = self.attached, None
                pose = self.cards[card].pose
                self._drop_loose(card, pose[0, 3], pose[1, 3], _yaw(pose))
        self._save()

    def _over_deal_area(self, point) -> bool:
        (cx, cy), (w, h) = self.config.cell.deal_centre, self.config.cell.deal_size
        return abs(point[0] - cx) <= w / 2 and abs(point[1] - cy) <= h / 2

    @_locked
    def grip(self, closed: bool) -> str:
        seen = self._grip(closed)
        self._save()
        return seen

    def _grip(self, closed: bool) -> str:
        """Close (squeeze the ball) or open the gripper. Opening on a card sucks it; closing with
        a card on the cup squirts it off and it lands in the slot or place below. Returns what
        happened: "picked CARD", "released CARD to ...", or "none"."""
        was_closed, self.gripper_closed = self.gripper_closed, closed
        if closed and not was_closed and self.attached is not None:
            card, self.attached = self.attached, None
            if self.stuck is not None:  # the card stuck under it falls off first, where it is
                stuck, self.stuck = self.stuck, None
                pose = self.cards[stuck].pose
                self._drop_loose(stuck, pose[0, 3], pose[1, 3], _yaw(pose))
            state = self._landing(self.cards[card].pose)
            self._set_card(card, state)
            return f"released {card} to {state.where}"
        if not closed and was_closed and self.attached is None:
            card = self._touched_card()
            if card is not None:
                under = self._stuck_under(card) if "double_pick" in self.mishaps else None
                was = self.cards[card]
                self.attached = card
                self._attach_offset = np.linalg.inv(self.tcp) @ was.pose
                self._set_card(card, CardState("cup", was.pose))
                self.picks[str(card)] = self.picks.get(str(card), 0) + 1
                if was.where == "deal":
                    self.last_pick = {"card": str(card), **_pick_error(self._attach_offset)}
                if under is not None:
                    self.mishaps.discard("double_pick")
                    self.stuck = under
                    self._stuck_offset = np.linalg.inv(self.tcp) @ self.cards[under].pose
                    self._set_card(under, CardState("cup", self.cards[under].pose))
                    return f"picked {card} and {under}"
                return f"picked {card}"
        return "none"

    def _stuck_under(self, card: Card) -> Card | None:
        """The highest loose card under ``card`` (the one that sticks to it in a double pick)."""
        state = self.cards[card]
        if state.where != "deal":
            return None
        outline = card_outline(*state.pose[:2, 3], _yaw(state.pose))
        under = [(s.index, c) for c, s in self.cards.items() if c != card and s.where == "deal" and s.index < state.index
                 and _overlap(outline, card_outline(*s.pose[:2, 3], _yaw(s.pose)))]
        return max(under)[1] if under else None

    def _touched_card(self) -> Card | None:
        """The card under the cup: the nearest surface within CONTACT_MM, only a top card of a stack;
        pressed onto loose cards (the ball gives up to SQUASH_MM), the top one of those under it."""
        tip = self.tcp[:3, 3]
        loose = []
        for card, state in self.cards.items():
            if state.where == "deal":
                local = np.linalg.inv(state.pose) @ np.append(tip, 1.0)
                top = state.pose[2, 3] + CARD_T / 2
                if abs(local[0]) <= CARD_W / 2 and abs(local[1]) <= CARD_H / 2 and top - SQUASH_MM <= tip[2] <= top + CONTACT_MM:
                    loose.append((state.index, card))
        if loose:
            return max(loose)[1]
        best, best_dist = None, CONTACT_MM
        box_top = max((s.index for s in self.cards.values() if s.where == "box"), default=-1)
        for card, state in self.cards.items():
            if state.where in ("cup", "deal") or (state.where == "box" and state.index != box_top):
                continue
            local = np.linalg.inv(state.pose) @ np.append(tip, 1.0)
            inside = abs(local[0]) <= CARD_W / 2 and abs(local[1]) <= CARD_H / 2
            dist = abs(abs(local[2]) - CARD_T / 2)
            if inside and dist <= best_dist:
                best, best_dist = card, dist
        return best

    def _landing(self, pose: np.ndarray) -> CardState:
        g = self.geometry
        centre = pose[:3, 3]
        targets = [("rack", g.slot_card(s), {"slot": s}) for s in range(13)]
        targets += [("play", g.place_card(p, i), {"place": p, "index": i}) for p, n in PLACE_SIZES.items() for i in range(n)]
        occupied = {(s.where, s.slot, s.place, s.index) for s in self.cards.values()}
        for where, target, extra in sorted(targets, key=lambda t: np.linalg.norm(t[1][:3, 3] - centre)):
            if np.linalg.norm(target[:3, 3] - centre) > LAND_MM:
                break
            key = (where, extra.get("slot"), extra.get("place"), extra.get("index"))
            if key not in occupied:
                return CardState(where, target, **extra)
        flat = np.eye(4)  # it falls on the table, face up, where it was let go
        flat[:2, 3] = centre[:2]
        flat[2, 3] = self.config.cell.table_z + CARD_T / 2
        return CardState("table", flat)

    # --- state and camera -----------------------------------------------------------------------
    @_locked
    def state(self) -> dict:
        return {"cards": {str(c): s.to_json() for c, s in self.cards.items()},
                "gripper": "closed" if self.gripper_closed else "open",
                "attached": str(self.attached) if self.attached else None, "picks": dict(self.picks),
                "stuck": str(self.stuck) if self.stuck else None, "last_pick": self.last_pick,
                "mishaps": sorted(self.mishaps)}

    @_locked
    def render(self, camera: np.ndarray | None = None, size: float = 1.0) -> np.ndarray:
        """A BGR photo from ``camera`` (4x4 camera frame, mm; default: the eye-in-hand camera);
        ``size`` < 1 gives a smaller picture of the same view, rendered at its own size (cheaper)."""
        cam = self.geometry.camera_frame(self.tcp) if camera is None else camera
        scale = self.config.sim.render_scale if size == 1.0 else 1.0
        w, h = int(round(self.intrinsics.width * size)), int(round(self.intrinsics.height * size))
        rw, rh = int(round(w * scale)), int(round(h * scale))
        _, _, rgba, _, _ = self.client.getCameraImage(rw, rh, *self._view(cam), renderer=pybullet.ER_TINY_RENDERER,
                                                       lightDirection=[0.3, -0.4, 1.0], shadow=0)
        bgr = cv2.cvtColor(np.asarray(rgba, np.uint8).reshape(rh, rw, 4), cv2.COLOR_RGBA2BGR)
        return cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA) if (rw, rh) != (w, h) else bgr

    @_locked
    def add_mark(self, pose: np.ndarray, bgr: tuple[int, int, int], half_mm: float = 5.0) -> int:
        """A small flat coloured square at ``pose`` (for calibration photos)."""
        rgba = [bgr[2] / 255, bgr[1] / 255, bgr[0] / 255, 1.0]
        return self._box(pose[:3, 3], (half_mm, half_mm, 0.5), rgba, pose[:3, :3])

    @_locked
    def add_board(self, pose: np.ndarray, image: np.ndarray, size_mm: tuple[float, float]) -> int:
        """A flat printed sheet (a calibration board) at ``pose``: ``image`` upright seen from +z,
        its top-left corner at local (-w/2, +h/2), ``size_mm`` (w, h)."""
        w, h = size_mm[0] / 2000, size_mm[1] / 2000
        mesh = self.workdir / f"sheet-{len(self._textures)}.obj"
        mesh.write_text(f"v {-w} {-h} 0\nv {w} {-h} 0\nv {w} {h} 0\nv {-w} {h} 0\n"
                        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\nf 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")
        png = mesh.with_suffix(".png")
        cv2.imwrite(str(png), image)
        self._textures[("sheet", str(png))] = texture = self.client.loadTexture(str(png))
        vis = self.client.createVisualShape(pybullet.GEOM_MESH, fileName=str(mesh))
        body = self.client.createMultiBody(0, -1, vis, (pose[:3, 3] / 1000).tolist(), _quaternion(pose[:3, :3]))
        self.client.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1])
        return body

    @_locked
    def remove(self, body: int) -> None:
        """Take away a body added for photos (a mark, a board)."""
        self.client.removeBody(body)

    @_locked
    def segmentation(self, camera: np.ndarray) -> np.ndarray:
        """Which body each pixel of a photo from ``camera`` shows (for visibility checks)."""
        w, h = self.intrinsics.width, self.intrinsics.height
        seg = self.client.getCameraImage(w, h, *self._view(camera), renderer=pybullet.ER_TINY_RENDERER)[4]
        return np.asarray(seg, np.int64).reshape(h, w) & ((1 << 24) - 1)

    def body_of(self, card: Card) -> int:
        return self._bodies[card]

    def _view(self, camera: np.ndarray) -> tuple[list, list]:
        """PyBullet view and projection matrices of a camera frame (x right, y down, z forward),
        kept clear of the cards' planes (PLANE_CLEARANCE_MM)."""
        camera = _clear_of_planes(camera, [s.pose for s in self.cards.values()])
        eye = camera[:3, 3] / 1000
        view = self.client.computeViewMatrix(eye.tolist(), (eye + camera[:3, 2]).tolist(), (-camera[:3, 1]).tolist())
        proj = self.client.computeProjectionMatrixFOV(self.intrinsics.fov_y_deg,
                                                      self.intrinsics.width / self.intrinsics.height, 0.02, 4.0)
        return view, proj

    def close(self) -> None:
        self.client.disconnect()
        self._dir.cleanup()
