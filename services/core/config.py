"""The cell's configuration: one TOML file, loaded into frozen, typed objects at start.

Every section has defaults that run the simulated cell; a bad file fails at load with a
message that names the file, the dotted key and what was expected.
"""
from __future__ import annotations

import enum
import socket
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

from .errors import ConfigError
from .typed import Invalid, Range, build

Pose = tuple[float, float, float, float, float, float]
Vec3 = tuple[float, float, float]
Positive = Annotated[float, Range(0, above=True)]
NonNegative = Annotated[float, Range(0)]
Fraction = Annotated[float, Range(0, 1)]
Port = Annotated[int, Range(1, 65535)]
Seed = Annotated[int, Range(0)]


class ZenohMode(enum.Enum):
    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


@dataclass(frozen=True)
class TlsConfig:
    """TLS links with mutual authentication: the cell's authority, this identity's certificate
    and key (``poker-certs init``); endpoints are then ``tls/host:port``."""

    ca: str
    certificate: str
    key: str

    def check(self) -> None:
        for name in ("ca", "certificate", "key"):
            if not Path(getattr(self, name)).is_file():
                raise Invalid(name, f"file {getattr(self, name)} not found")


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh settings, inline or as a path to a Zenoh JSON5 file (then the inline ones are unused)."""

    mode: ZenohMode = ZenohMode.PEER
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str | None = None
    tls: TlsConfig | None = None  # plain TCP when absent (the one-machine default)
    # a link that carries nothing this long is taken as lost (its services' liveliness goes, pending
    # calls end at once): Zenoh's 10 s, shorter where a cut cable must stop a round sooner
    lease_s: Annotated[float, Range(0.5, 60)] = 10.0

    def check(self) -> None:
        for key in ("listen", "connect"):
            _check_endpoints(key, getattr(self, key))


ADDRESSED = ("tcp", "udp", "tls", "quic", "ws")  # protocol/host:port
LOCATORS = ADDRESSED + ("unixsock-stream", "unixpipe", "serial", "vsock")


def endpoint_error(endpoint: str) -> str | None:
    """Why ``endpoint`` is not a Zenoh endpoint (``tcp/10.0.0.5:7447``), or None when it is."""
    proto, _, rest = endpoint.partition("/")
    locator = rest.split("?")[0].split("#")[0]
    if proto not in LOCATORS or not locator:
        return f"endpoint {endpoint!r} is not of the form protocol/host:port (e.g. tcp/127.0.0.1:7447)"
    if proto in ADDRESSED:
        host, _, port = locator.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            return f"endpoint {endpoint!r}: expected host:port after {proto}/, with a port 0..65535"
    return None


def _check_endpoints(key: str, endpoints: tuple[str, ...]) -> None:
    for endpoint in endpoints:
        error = endpoint_error(endpoint)
        if error:
            raise Invalid(key, error)


@dataclass(frozen=True)
class RouterConfig:
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    acl: str = ""  # the access-control file the router enforces (``poker-certs acl``); empty: none

    def check(self) -> None:
        _check_endpoints("listen", self.listen)


class ArmBackend(enum.Enum):
    SIM = "sim"
    MODBUS = "modbus"


@dataclass(frozen=True)
class ModbusConfig:
    host: str = "127.0.0.1"
    port: Port = 502
    unit_id: Annotated[int, Range(0, 255)] = 1
    timeout_s: Positive = 2.0
    heartbeat_s: Annotated[float, Range(0.05, 10)] = 0.5
    reconnect_max_s: Positive = 5.0
    move_timeout_s: Positive = 60.0


@dataclass(frozen=True)
class ArmConfig:
    backend: ArmBackend
    speed_percent: int = 100
    modbus: ModbusConfig = field(default_factory=ModbusConfig)
    # the arm's record of the operations it started and finished (SQLite), so that an arm restarted
    # in the middle of a skill never runs it again; empty: beside conductor.journal (<journal>.arm-ops)
    ops: str = ""

    def check(self) -> None:
        if not 5 <= self.speed_percent <= 100:
            raise Invalid("speed_percent", f"expected 5..100, got {self.speed_percent}")


class CameraBackend(enum.Enum):
    SIM = "sim"
    OPENCV = "opencv"
    FILES = "files"
    TMVISION = "tmvision"  # the TM5-900's eye-in-hand camera: TMflow posts its pictures to us


@dataclass(frozen=True)
class TmVisionConfig:
    """The external-detection HTTP server TMflow's Vision node posts to (its address in TMflow)."""

    host: str = "127.0.0.1"
    port: Port = 6189
    timeout_s: Positive = 10.0  # for the robot's picture after the vision job is asked for


@dataclass(frozen=True)
class Intrinsics:
    width: Annotated[int, Range(16, 20000)] = 1280
    height: Annotated[int, Range(16, 20000)] = 960
    fov_y_deg: Annotated[float, Range(1, 179)] = 60.0


@dataclass(frozen=True)
class CameraConfig:
    backend: CameraBackend
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    device: str = "0"
    folder: str = ""
    tmvision: TmVisionConfig = field(default_factory=TmVisionConfig)
    jpeg_quality: Annotated[int, Range(1, 100)] = 92
    stream_hz: Annotated[float, Range(0, 60)] = 0.0


RUNTIMES = ("onnxruntime", "opencv")  # the ONNX runtimes a model can run in


@dataclass(frozen=True)
class DetectorConfig:
    model: str = ""  # an ONNX file or a shipped model's name; empty: the shipped real-deck rack model (cards-decks-rack)
    # the detector's and the corner classifier's runtimes, "opencv" (DNN) or "onnxruntime": each the
    # one bench/bench_detector.py measured faster on its own model on a 2-core CPU (the detector:
    # ONNX Runtime in every run of sessions 28 and 37, OpenCV DNN in sessions 24-25; MODEL_CARD.md)
    runtime: str = "onnxruntime"
    corner_runtime: str = "onnxruntime"
    confidence: Annotated[float, Range(0, 1, above=True)] = 0.1
    nms_iou: Annotated[float, Range(0, 1, above=True)] = 0.45
    # a read is accepted only when every one of its 13 cards is at least this confident: an
    # unsure card costs another photo, never a wrong card played
    accept_confidence: Fraction = 0.5
    # The second look (services/detector/corners.py): each slot's card is the corner classifier's
    # read of its crops: at least ``corner_sure`` probable and the detector's own card there, or
    # alone at least ``corner_alone`` probable, giving the detector's other card there at most
    # ``corner_veto`` (``corner_alone`` 1: always the detector's too; absent: the classifier's own,
    # its metadata ``corner_alone``, as sure as its nets' product must be to be as safe); "" = the shipped
    # ensemble (cards-corners-ensemble: three index nets, two face nets), "cards-corners" = the shipped single nets (one
    # a view), or a path; "off" = the detector alone (the paper's rule)
    corners: str = ""
    # 0.3 until session 19, which accepted a QC as the KC the detector and the classifier read at
    # 0.43 and 0.47 (MODEL_CARD.md)
    corner_sure: Fraction = 0.5
    corner_alone: Fraction | None = None
    corner_veto: Fraction = 0.02
    # a slot whose card the first net of each view and the detector agree on at least this sure is
    # not shown to the classifier's other nets (an ensemble's; 1: every slot to every net)
    corner_settled: Fraction = 0.97
    # a slot whose card the classifier and the detector do not agree on is looked at again, with the
    # index view's crop scaled by each of these (wider: more of the card); the looks' geometric mean
    # decides (services/detector/corners.py zoomed_looks); () = one look
    corner_zooms: Annotated[tuple[float, ...], Range(0.5, 2.0)] = (1.15, 1.3)
    # the detector's second stage in the rack read (services/detector/boxes.py): where the detector's
    # card and the corner classifier's differ at a slot, this box classifier reads the detector's box
    # there; where it reads the corner classifier's card at least ``box_sure``, that card needs only
    # ``seconded_alone`` to be read against the detector, giving the detector's card at most
    # ``seconded_veto`` (MODEL_CARD.md); "" = the shipped one (cards-boxes), a path, or "off"
    boxes: str = ""
    box_sure: Fraction = 0.45
    seconded_alone: Fraction = 0.94
    seconded_veto: Fraction = 0.05
    # where the corner classifier reads a card against the detector and the box classifier reads yet
    # another at least this sure, the slot is not read (1: only a certain box read stops it). Off by
    # default: at 0.7 it refused 15 first photos of 2,000 held-out ones, each read right by the corner
    # classifier (0.98-1.00; the box classifier 0.71-0.85), and no wrong one; its one catch (session 19)
    # suit_alone now refuses as well (MODEL_CARD.md, session 22)
    box_objects: Fraction = 1.0
    # a card read against the detector with the detector's rank in another suit needs the corner
    # classifier at least this sure: the small suit signs of an index are where the classifiers err
    # alike (a spider JS read as JC at 0.988, the box classifier 0.91; MODEL_CARD.md, session 20);
    # absent: the classifier's own, its metadata ``suit_alone`` (the shipped ensemble's 0.99; none: 0)
    suit_alone: Fraction | None = None
    # a slot read as a black suit is refused where its rank is inked as red as the photo's hearts
    # (corners.INK_GAP; off: false)
    ink_check: bool = True
    # the big pips' witness of each number card's suit (services/detector/pips.py; not of courts and
    # aces): a read whose number card the pips classifier reads in another suit at least ``pips_sure``
    # is refused, and the conductor takes another photo; "" = the shipped one (cards-pips), a path, or "off"
    pips: str = ""
    pips_sure: Fraction = 0.85
    # and the rank of a card the corner classifier read alone where the detector found no index: where a
    # lamp's highlight washed out at least ``alone_washed`` of its rank (the index crop's upper half), its
    # pips must read its rank at least ``pips_rank_sure`` (a court's or an ace's cannot: refused), else the
    # conductor takes another photo (the index nets read a washed-out nicu 9C as 5C at 0.96); where the cell
    # knows its deck, its faces at their bar to second the card witness it instead
    alone_washed: Fraction = 0.25
    pips_rank_sure: Fraction = 0.5
    # the deck the cell plays with, where it knows it: a deck folder (an enrolment's, or any in the
    # layout of services/core/decks.py); its faces read each slot as well (services/detector/faces.py).
    # "" = an unknown deck
    deck: str = ""
    # The rows of the rack's visible corner indices in the photo, as [y_min, y_max] pixel bands.
    y_bands: tuple[tuple[float, float], ...] = ()
    annotated_dir: str = "runs/detector"
    max_image_pixels: Annotated[int, Range(1024, 400_000_000)] = 50_000_000  # a bigger photo is refused unread

    def check(self) -> None:
        for key in ("runtime", "corner_runtime"):
            if getattr(self, key) not in RUNTIMES:
                raise Invalid(key, f"expected {' or '.join(RUNTIMES)}, got {getattr(self, key)!r}")


class StrategyName(enum.Enum):
    GREEDY = "greedy"
    OPTIMAL = "optimal"


@dataclass(frozen=True)
class StrategyConfig:
    strategy: StrategyName = StrategyName.OPTIMAL
    tables: str = ""
    monte_carlo_s: Annotated[float, Range(0, 60)] = 0.0
    seed: Seed = 0


@dataclass(frozen=True)
class ConductorConfig:
    journal: str = "runs/journal.sqlite"
    confirm: bool = False
    photo_attempts: Annotated[int, Range(1, 20)] = 3
    out_dir: str = "runs/latest"


class DealKind(enum.Enum):
    BOX = "box"  # the dealer stacks the 13 cards in the get-card box (the paper)
    TABLE = "table"  # the dealer drops them face down anywhere in the marked deal area


@dataclass(frozen=True)
class GeometryConfig:
    """Where things are in the cell, base frame, mm / deg. Poses are TCP (suction cup tip) poses.

    The rack stands facing the camera at the photo pose: its slots are laid out in the camera's
    own frame, ``rack_distance_mm`` along the optical axis, so the photo shows them upright and
    nearly rectangular. Slots 0..5 are the lower (near) row, 6..12 the upper (far) row.
    """

    photo_pose: Pose = (100.0, 610.0, 250.0, 125.0, 0.0, 45.0)
    home_pose: Pose = (300.0, 100.0, 450.0, 180.0, 0.0, 90.0)
    middle_pose: Pose = (380.0, 100.0, 300.0, 180.0, 0.0, 45.0)
    tool: Pose = (0.0, 0.0, 90.0, 0.0, 0.0, 0.0)
    camera_mount: Pose = (0.0, 0.0, 0.0, 0.0, 0.0, 180.0)
    table_z: float = 0.0
    box_xy: tuple[float, float] = (250.0, -330.0)
    box_yaw_deg: float = 0.0
    rack_distance_mm: float = 330.0
    rack_pitch_mm: Positive = 66.0
    rack_rows: tuple[int, int] = (6, 7)
    rack_row_y_mm: tuple[float, float] = (35.0, -70.0)  # card centres, image-down, in the camera frame
    rack_row_z_mm: tuple[float, float] = (-20.0, 20.0)  # towards / away from the camera
    rack_board_fraction: Annotated[float, Range(0, 0.9)] = 0.38  # share of each card's height hidden behind the board
    play_xy: dict[str, tuple[float, float]] = field(default_factory=lambda: {
        "front": (600.0, 140.0), "middle": (505.0, 175.0), "back": (410.0, 175.0)})
    play_pitch_mm: Positive = 70.0
    deal: DealKind = DealKind.BOX
    # the marked deal area of deal = "table" (axis-aligned on the table, its centre and size, mm),
    # and the TCP pose whose photo shows all of it
    deal_centre: tuple[float, float] = (510.0, -350.0)
    deal_size: tuple[Positive, Positive] = (380.0, 260.0)
    overview_pose: Pose = (510.0, -350.0, 330.0, 180.0, 0.0, 0.0)
    approach_mm: Annotated[float, Range(5, 300)] = 50.0
    workspace_min: Vec3 = (-300.0, -700.0, -2.0)
    workspace_max: Vec3 = (900.0, 900.0, 1000.0)

    def check(self) -> None:
        if sum(self.rack_rows) != 13:
            raise Invalid("rack_rows", f"the rack holds 13 cards, the rows give {sum(self.rack_rows)}")
        if set(self.play_xy) != {"front", "middle", "back"}:
            raise Invalid("play_xy", "expected the places front, middle and back")
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max)):
            raise Invalid("workspace_min", "every minimum must be below its maximum")


@dataclass(frozen=True)
class CalibrationConfig:
    """The paper's camera-to-base map for photos at the photo pose (B = T C, pixels to base x, y),
    and the camera model measured from photos of a ChArUco board (``poker-arm calibrate --board``):
    the camera matrix, the lens distortion and the hand-eye transform (the camera frame in the
    TCP frame, a TM pose), with the residuals it leaves at the deal area and the rack."""

    camera_to_base: tuple[tuple[float, float, float], ...] = ()
    residual_mm: float | None = None
    points: int = 0
    camera_matrix: tuple[tuple[float, float, float], ...] = ()
    distortion: tuple[float, ...] = ()
    hand_eye: Pose | None = None
    board_views: int = 0
    reprojection_px: float | None = None
    residual_deal_mm: float | None = None
    residual_rack_mm: float | None = None

    def check(self) -> None:
        if self.camera_to_base and len(self.camera_to_base) != 3:
            raise Invalid("camera_to_base", "expected 3 rows of 3 numbers")
        if self.camera_matrix and len(self.camera_matrix) != 3:
            raise Invalid("camera_matrix", "expected 3 rows of 3 numbers")
        if bool(self.camera_matrix) != (self.hand_eye is not None):
            raise Invalid("hand_eye" if self.camera_matrix else "camera_matrix",
                          "the camera model needs both camera_matrix and hand_eye (poker-arm calibrate --board)")
        if len(self.distortion) not in (0, 4, 5, 8, 12, 14):
            raise Invalid("distortion", f"expected 4, 5, 8, 12 or 14 coefficients (OpenCV's), got {len(self.distortion)}")


@dataclass(frozen=True)
class SimConfig:
    seed: Seed = 0
    render_scale: Annotated[float, Range(0.25, 4)] = 1.0  # render this much larger, then downscale: sharp corner indices
    deck: str = "knoll"  # a shipped deck, a drawn style, or a deck folder (services/core/decks.py)
    time_scale: NonNegative = 0.0  # 0: as fast as possible; 1: real time (wall time follows robot time)
    emulator_time_scale: NonNegative = 0.01  # the TM emulator's wall seconds per robot second of motion
    emulator_listen: tuple[str, int] = ("127.0.0.1", 5020)  # where poker-sim serves the TM emulator
    # where the twin hosted by the arm service keeps its world (cards, arm, sucker), so that it
    # outlives a restart of the arm; empty: beside conductor.journal (<journal>.twin.json)
    world: str = ""

    def check(self) -> None:
        from .decks import deck_spec_error

        error = deck_spec_error(self.deck)
        if error:
            raise Invalid("deck", error)


@dataclass(frozen=True)
class ViewConfig:
    """The operator's page, ``poker-view``. Bound to 127.0.0.1, ::1 or localhost its controls are
    open to whoever reaches the page; bound to any other address they need ``token`` (without one
    the page is read-only). A token, once set, is needed on every address."""

    host: str = "127.0.0.1"
    port: Port = 8470
    token: str = ""  # at least 16 characters; the operator opens http://host:port/#token=...

    def check(self) -> None:
        if not self.host.strip() or any(c in self.host for c in "/ "):
            raise Invalid("host", f"expected an address or host name to bind, got {self.host!r}")
        if self.token and (len(self.token) < 16 or not self.token.isprintable() or " " in self.token):
            raise Invalid("token", "expected at least 16 printable characters without spaces (or none)")

    @property
    def loopback(self) -> bool:
        return self.host in ("127.0.0.1", "::1", "localhost")

    @property
    def url(self) -> str:
        host = socket.gethostname() if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"


@dataclass(frozen=True)
class CellConfig:
    """The whole cell. ``source`` is the file it came from (for messages)."""

    table: str = "t1"
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    arm: ArmConfig = field(default_factory=lambda: ArmConfig(backend=ArmBackend.SIM))
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(backend=CameraBackend.SIM))
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    conductor: ConductorConfig = field(default_factory=ConductorConfig)
    cell: GeometryConfig = field(default_factory=GeometryConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    view: ViewConfig = field(default_factory=ViewConfig)
    source: str = field(default="<defaults>", compare=False)

    @property
    def prefix(self) -> str:
        return f"poker/{self.table}"

    def check(self) -> None:
        if not self.table or any(c in self.table for c in "/*$#?@ "):
            raise Invalid("table", f"expected a plain name without / * $ # ? @ or spaces, got {self.table!r}")
        if self.cell.deal is DealKind.TABLE:
            self._check_overview()

    def _check_overview(self) -> None:
        """The deal area lies inside the workspace, and the photo at the overview pose shows all of it."""
        import math

        import numpy as np

        from .poses import pose_to_matrix

        g, i = self.cell, self.camera.intrinsics
        (cx, cy), (w, h) = g.deal_centre, g.deal_size
        corners = np.array([(cx + sx * w / 2, cy + sy * h / 2, g.table_z) for sx in (-1, 1) for sy in (-1, 1)])
        lo, hi = np.array(g.workspace_min[:2]), np.array(g.workspace_max[:2])
        if np.any(corners[:, :2] < lo) or np.any(corners[:, :2] > hi):
            raise Invalid("cell.deal_size", "the deal area reaches outside the workspace (cell.workspace_min/max)")
        camera = pose_to_matrix(g.overview_pose) @ pose_to_matrix(g.camera_mount)
        local = (corners - camera[:3, 3]) @ camera[:3, :3]
        f = i.height / 2 / math.tan(math.radians(i.fov_y_deg) / 2)
        u, v = i.width / 2 + f * local[:, 0] / local[:, 2], i.height / 2 + f * local[:, 1] / local[:, 2]
        if np.any(local[:, 2] <= 0) or np.any((u < 0) | (u > i.width) | (v < 0) | (v > i.height)):
            raise Invalid("cell.overview_pose", f"its photo does not show the whole deal area ({w:g} x {h:g} mm at "
                                                f"({cx:g}, {cy:g})): raise it or aim it at the area's centre")


def load_config(path: str | Path | None) -> CellConfig:
    """Load and validate a cell config file; ``None`` gives the defaults (the simulated cell)."""
    if path is None:
        return CellConfig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        config = build(CellConfig, data)
    except Invalid as exc:
        raise ConfigError(f"{path}: {exc}") from None
    config = replace(config, source=str(path))
    if config.zenoh.config_file:
        zpath = Path(config.zenoh.config_file)
        if not zpath.is_absolute():
            zpath = path.parent / zpath
        if not zpath.exists():
            raise ConfigError(f"{path}: zenoh.config_file: file {zpath} not found")
        config = replace(config, zenoh=replace(config.zenoh, config_file=str(zpath)))
    return config
