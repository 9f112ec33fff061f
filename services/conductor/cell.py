"""The conductor's view of the cell over Zenoh: the ``Cell`` a round needs, as calls to the
arm, camera, detector, strategy and (on the simulated cell) sim services."""
from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np

from services.core.camera_model import CameraModel
from services.core.cell import Geometry
from services.core.config import CellConfig
from services.core.images import decode_image
from services.core.poses import pose_to_matrix
from services.core.tabletop import find_cards
from services.core.zservice import Binary, Client, Service, wait_until
from .pictures import hands_picture

SKILL_TIMEOUT_S = 120.0
LINK_SETTLE_S = 1.0  # how long a link is looked at before it is taken as still there


class ZenohCell:
    def __init__(self, client: Client, service: Service, out_dir: Path, config: CellConfig = CellConfig()):
        self.client = client
        self.service = service
        self.out_dir = Path(out_dir)
        self.geometry = Geometry(config.cell)
        self.camera_model = CameraModel.from_config(config)  # measured by poker-arm calibrate --board, else nominal
        self._max_pixels = 4 * config.camera.intrinsics.width * config.camera.intrinsics.height
        self._looks = 0
        self._annotated: bytes | None = None
        self._lock = threading.Lock()
        self._sub = client.session.declare_subscriber(f"{client.prefix}/detector/annotated", self._on_annotated)

    def _on_annotated(self, sample) -> None:
        with self._lock:
            self._annotated = sample.payload.to_bytes()

    def deal(self, seed, cards):
        if seed is None and cards is None:
            return None  # a real cell: the players deal
        request = {"seed": seed} if cards is None else {"cards": cards}
        return self.client.call("sim", "deal", request, timeout=30)["dealt"]

    def get_card(self, slot, op):
        return self.client.call("arm", "get_card", {"slot": slot, "op": op}, timeout=SKILL_TIMEOUT_S)

    def look_at_table(self, op: str) -> dict:
        """The overview pose, a photo, the card backs found in it (mapped to the base frame through
        the camera model at the pose the arm reports); the outlines written as a picture."""
        self.client.call("arm", "overview_pose", {"op": op}, timeout=SKILL_TIMEOUT_S)
        tcp = pose_to_matrix(self.client.state("arm")["pose"])
        frame = self.client.call("camera", "capture", timeout=30)
        view = find_cards(decode_image(frame.data, self._max_pixels), self.camera_model, tcp, self.geometry)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._looks += 1
        picture = self.out_dir / f"table-{self._looks:02d}.jpg"
        cv2.imwrite(str(picture), view.picture)
        return {"cards": [c.to_json() for c in view.cards], "picture": str(picture)}

    def take_card(self, slot: int, card: dict, op: str) -> dict:
        request = {"slot": slot, "x": card["x"], "y": card["y"], "yaw_deg": card["yaw_deg"], "op": op}
        return self.client.call("arm", "take_card", request, timeout=SKILL_TIMEOUT_S)

    def photo_pose(self, offset, op):
        return self.client.call("arm", "photo_pose", {"offset": offset, "op": op}, timeout=SKILL_TIMEOUT_S)

    def detect(self):
        return self.client.call("detector", "detect", Binary(b"", "image/jpeg"), timeout=60)

    def arrange(self, cards, slots):
        return self.client.call("strategy", "arrange", {"cards": cards, "slots": slots}, timeout=30)

    def play_card(self, slot, place, index, op):
        return self.client.call("arm", "play_card", {"slot": slot, "place": place, "index": index, "op": op},
                                timeout=SKILL_TIMEOUT_S)

    def carry(self, to, op):
        return self.client.call("arm", "carry", {**to, "op": op}, timeout=SKILL_TIMEOUT_S)

    def arm_state(self):
        return self.client.state("arm")

    def alive(self, service):
        return self.client.alive(service)

    def linked(self) -> bool:
        """Whether this session is still connected to a router or a peer, asked when a call got no
        answer: a call cut by the loss of the conductor's own link ends a few milliseconds before
        the lost link leaves the session's list, so a link still listed is looked at a while."""
        info = self.client.session.info
        return not wait_until(lambda: not (list(info.routers_zid()) or list(info.peers_zid())), LINK_SETTLE_S, 0.02)

    def world(self) -> dict:
        """The twin's state; only a round the twin dealt asks, so its absence is an error."""
        return self.client.state("sim")

    def show(self, round_state: dict) -> dict:
        """Write (and publish) the pictures for the human double-check."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        picture = hands_picture(round_state["arrangement"], f"round {round_state['round']}")
        cv2.imwrite(str(self.out_dir / "hands.png"), picture)
        ok, png = cv2.imencode(".png", picture)
        self.service.publish("hands", Binary(png.tobytes(), "image/png", {"round": round_state["round"]}), block=True)
        written = {"hands": str(self.out_dir / "hands.png")}
        with self._lock:
            annotated = self._annotated
        if annotated:
            image = cv2.imdecode(np.frombuffer(annotated, np.uint8), cv2.IMREAD_COLOR)
            cv2.imwrite(str(self.out_dir / "detection.jpg"), image)
            written["detection"] = str(self.out_dir / "detection.jpg")
        return written

    def close(self) -> None:
        self._sub.undeclare()
