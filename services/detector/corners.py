"""The second look at a rack photo: each slot's card cut out with the cell geometry in the views
of a small classifier (``cards-corners.onnx``: the upper-left index, the card's upper half), and
read by it independently of the detector.

The detector is confidently wrong on glyphs it has never seen (MODEL_CARD.md); the classifier,
trained on the crops alone, is far surer of them. A read of a printed deck is the classifier's,
slot by slot, each card either very probable or the detector's own card at that corner too
(:func:`arbitrate`); on empty slots the classifier was far from sure (MODEL_CARD.md). The cuts are
placed by the geometry, registered on the photo by the detector's own boxes (their median offset
from where the slots' indices should appear), so a nudged photo pose or a deck whose index sits a
little off the nominal place still gives the index view its index in the middle of its crop.

Each view is read by an ensemble of nets trained apart (the shipped file: three index nets, two
face nets). The first net of each view reads every slot; the others only the slots where those and
the detector do not already agree surely (``detector.corner_settled``), which keeps the read within
its time.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from services.core.cards import DETECTOR_CLASSES
from services.core.cell import CARD_H, INDEX_CENTRE, Geometry
from services.core.config import Intrinsics
from services.core.errors import ConfigError
from .decode import Detections

if TYPE_CHECKING:
    from .faces import FaceReads


@dataclass(frozen=True)
class View:
    """Where a classifier looks on each rack card: a rectangle of the card's face (mm in the
    card's frame: x right, y up, from its centre) and the crop's pixels (w, h); and how much its
    net's rank counts where views are combined (its rank probabilities raised to this power)."""
    name: str
    centre_mm: tuple[float, float]
    size_mm: tuple[float, float]
    size_px: tuple[int, int]
    rank_weight: float = 1.0

    @property
    def px_per_mm(self) -> float:
        return self.size_px[0] / self.size_mm[0]


VIEWS = {v.name: v for v in (
    # the top-left index (rank and suit) with room, at about 2.2 px/mm: the rack photo's own scale
    View("index", INDEX_CENTRE, (22.0, 33.0), (48, 72)),
    # the card's upper half with room, above any rack's board: the index and the pips, at 1.14 px/mm.
    # Half the pips show: its ranks count half (held-out crops: a 9 read as a 10 at 0.93 outvoted
    # the index; 2 of 2,600 then sure and wrong, none at half)
    View("face", (0.0, CARD_H / 2 + 3 - 26), (70.0, 52.0), (80, 60), rank_weight=0.5),
    # the face view without the index column (from 13 mm left of the card's centre, right of every
    # index of the shipped and held-out decks but spaced's 10): the big pips alone, read for their
    # suit where the index's own sign is lost to glare or dark (MODEL_CARD.md, session 38)
    View("pips", (11.0, CARD_H / 2 + 3 - 26), (48.0, 52.0), (56, 60)),
    # not on the rack: a square about a box the detector found in any photo, BOX_CONTEXT times the
    # box's longer side (boxes.py, the detector's second stage), at whatever scale the photo has
    View("box", (0.0, 0.0), (0.0, 0.0), (48, 48)),
)}
INDEX_VIEW = VIEWS["index"]
BOX_VIEW = VIEWS["box"]
# one net a view (``detector.corners = "cards-corners"``)
SHIPPED_CORNERS = Path(__file__).with_name("weights") / "cards-corners.onnx"
# the default: three index nets and two face nets; with the zoomed second looks (``zoomed_looks``)
# and the box classifier's seconding, 98.0 % of 1,000 held-out photos read from the first photo and
# 99.9 % within three (MODEL_CARD.md, session 22; two nets a view, session 15's, 96.8 / 99.7 on other deals)
SHIPPED_ENSEMBLE = SHIPPED_CORNERS.with_name("cards-corners-ensemble.onnx")


def corners_path(spec: str | Path) -> Path:
    """A corner classifier from a path, or the name of a shipped one (``cards-corners``,
    ``cards-corners-ensemble``)."""
    return {p.stem: p for p in (SHIPPED_CORNERS, SHIPPED_ENSEMBLE)}.get(str(spec), Path(spec))


# A slot the detector found no index at is read by the classifier alone only when the crops are
# registered on the detector's boxes of at least this many slots: without them a crop may sit off
# its index, and a detector that sees nothing is a fault to show a person, not a read.
REGISTERED_SLOTS = 7
# How sure a classifier must be to read a card against the detector where its metadata does not say
# (``corner_alone``, written by ``corners combine --alone``): a product of more nets is surer, also
# when wrong, and needs more (MODEL_CARD.md)
ALONE = 0.85
# Where the detector found no index, sure faces read their card against a classifier less sure than
# this of its own. Off until the faces left out what a highlight washed out: a highlight over a 3's
# pips made sure faces read an ace (MODEL_CARD.md, sessions 32 and 36)
FACES_OVER_DOUBT = 0.75


# A slot read as a black suit whose rank is inked as red as the photo's hearts is refused, where the
# hearts are at least this much redder than the spades (off otherwise: konqi-modern's are not). Glare
# can leave a red index half a diamond that detector and classifier read as a sure spade (a nicu QD
# read as QS at 1.00); no read photo of 8 decks was flagged wrongly (MODEL_CARD.md, session 21)
INK_GAP = 0.2


def rank_redness(photo: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """[N]: how red the ink of each box's rank is (its top half; x1 y1 x2 y2, pixels of the BGR
    ``photo``): the median over its dark pixels of red less the larger of green and blue, each
    channel taken against the box's paper (its brightest tenth) so the light's colour cancels; NaN
    where a box holds no ink."""
    out = np.full(len(boxes), np.nan)
    for k, (x1, y1, x2, y2) in enumerate(boxes):
        box = photo[max(int(y1), 0):max(int(y1 + (y2 - y1) / 2), 0), max(int(x1), 0):max(int(np.ceil(x2)), 0)]
        if box.size == 0:
            continue
        f = box.reshape(-1, 3).astype(np.float32)
        grey = f.sum(1)
        tenth = int(0.9 * (len(grey) - 1))
        brightest = np.partition(grey, tenth)[tenth]
        paper = f[grey >= brightest].mean(0)
        ink = grey < 0.7 * paper.sum()
        if ink.sum() >= 5:
            n = f[ink] / np.maximum(paper, 1)
            out[k] = float(np.median(n[:, 2] - np.maximum(n[:, 1], n[:, 0])))
    return out


def red_black_reads(cards: np.ndarray, redness: np.ndarray, gap: float = INK_GAP) -> list[int]:
    """The slots whose card (DETECTOR_CLASSES index) is of a black suit but whose rank ``redness``
    is past half-way from the photo's other spades to its other hearts, where those differ by ``gap``."""
    suits = np.array([DETECTOR_CLASSES[c][-1] for c in cards])
    known = ~np.isnan(redness)
    flagged = []
    for slot in np.flatnonzero(np.isin(suits, ["S", "C"]) & known):
        others = known & (np.arange(len(cards)) != slot)
        hearts, spades = redness[others & (suits == "H")], redness[others & (suits == "S")]
        if len(hearts) and len(spades):
            h, s = float(np.median(hearts)), float(np.median(spades))
            if h - s >= gap and redness[slot] >= (h + s) / 2:
                flagged.append(int(slot))
    return flagged


def corner_quad(card_pose: np.ndarray, geometry: Geometry, intrinsics: Intrinsics, view: View) -> np.ndarray:
    """[4, 2] pixels of the photo at the photo pose (top-left, top-right, bottom-right, bottom-left)
    of the ``view``'s rectangle of a card at ``card_pose``."""
    (cx, cy), (w, h) = view.centre_mm, view.size_mm
    rect = np.array([[cx - w / 2, cy + h / 2, 0], [cx + w / 2, cy + h / 2, 0], [cx + w / 2, cy - h / 2, 0],
                     [cx - w / 2, cy - h / 2, 0]])
    return geometry.project(rect @ card_pose[:3, :3].T + card_pose[:3, 3], intrinsics)


def cut(photo: np.ndarray, quad: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """The crop (``size_px`` w, h; BGR) under ``quad`` (pixels of ``photo``)."""
    w, h = size_px
    target = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    matrix = cv2.getPerspectiveTransform(quad.astype(np.float32) - 0.5, target - 0.5)
    return cv2.warpPerspective(photo, matrix, (w, h), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE)


def registration(centres: np.ndarray, slots: np.ndarray, slot_pixels: np.ndarray) -> np.ndarray:
    """The photo's offset (dx, dy pixels) from the geometry: the median of the detected boxes'
    centres less the pixels where their slots' indices should be; (0, 0) without boxes."""
    if not len(centres):
        return np.zeros(2)
    return np.median(centres - slot_pixels[slots], axis=0)


class RackCorners:
    """Where each slot's crop (of ``view``) lies in a photo taken at the photo pose."""

    def __init__(self, geometry: Geometry, intrinsics: Intrinsics, view: View = INDEX_VIEW):
        self.intrinsics, self.view = intrinsics, view
        self.quads = np.stack([corner_quad(geometry.slot_card(s), geometry, intrinsics, view)
                               for s in range(13)])

    def quad(self, photo: np.ndarray, slot: int, offset_px, zoom: float = 1.0) -> np.ndarray:
        """[4, 2] pixels of ``photo`` (any size of the camera's aspect) under ``slot``'s crop,
        shifted by ``offset_px`` (camera pixels) and scaled by ``zoom`` about its centre (above 1:
        more of the card, each glyph smaller)."""
        scale = np.array([photo.shape[1] / self.intrinsics.width, photo.shape[0] / self.intrinsics.height])
        quad = self.quads[slot] + offset_px
        centre = quad.mean(0)
        return ((quad - centre) * zoom + centre) * scale

    def crop(self, photo: np.ndarray, slot: int, offset_px, zoom: float = 1.0) -> np.ndarray:
        return cut(photo, self.quad(photo, slot, offset_px, zoom), self.view.size_px)

    def box(self, photo: np.ndarray, slot: int, offset_px) -> np.ndarray:
        """x1 y1 x2 y2 (pixels of ``photo``) around ``slot``'s crop."""
        quad = self.quad(photo, slot, offset_px)
        return np.concatenate([quad.min(0), quad.max(0)]).astype(np.float32)

    def crops(self, photo: np.ndarray, offset_px, slots=range(13), zoom: float = 1.0) -> np.ndarray:
        """[len(slots), h, w, 3]: the crops of ``slots`` (default every slot)."""
        return np.stack([self.crop(photo, slot, offset_px, zoom) for slot in slots])


class CornerClassifier:
    """``cards-corners.onnx``: for each of its views (metadata ``view``: names, comma-separated;
    none: the index) an input of [N, 3, h, w] RGB crops in [0, 1] named as the view, and [N, 52]
    card probabilities out (DETECTOR_CLASSES order): the normalised product of every net's
    probabilities (metadata ``nets``: how many read each view)."""

    def __init__(self, path: str | Path = SHIPPED_CORNERS, runtime: str = "opencv"):
        from .inference import existing, open_net, read_metadata

        self.path = existing(corners_path(path), "corner classifier")
        meta, inputs = read_metadata(self.path)
        names = meta.get("view", INDEX_VIEW.name).split(",")
        self.views = [VIEWS[n] for n in names if n in VIEWS]
        sizes = list(inputs.values())
        if meta.get("task") != "card-corners" or len(self.views) != len(names) or sizes != [
                v.size_px[::-1] for v in self.views]:
            raise ConfigError(f"{self.path}: not a card-corner classifier (task card-corners, views of "
                              f"{', '.join(VIEWS)} with their input sizes)")
        counts = meta.get("nets", ",".join("1" * len(names))).split(",")
        self.nets = {v.name: int(n) for v, n in zip(self.views, counts)}  # each view's ensemble
        self.alone = probability(meta.get("corner_alone", ALONE), f"{self.path}: metadata corner_alone")
        self.suit = probability(meta["suit_alone"], f"{self.path}: metadata suit_alone") if "suit_alone" in meta else 0.0
        self.runtime = runtime
        self.stages = [{view: open_net(self.path, runtime, part) for view, part in stage.items()}
                       for stage in _view_stages(self.path, [v.name for v in self.views])]
        self._lock = threading.Lock()

    def probabilities(self, crops, settled=None) -> np.ndarray:
        """[N, 52] from the crops of each view (a list in the order of ``views``; one array for
        one view): every net's product, except where ``settled`` (of the first nets' [N, 52]
        probabilities: a mask of the crops they decide alone) spares the ensemble's other nets."""
        crops = [crops] if isinstance(crops, np.ndarray) else list(crops)
        return combined(self.products({v.name: c for v, c in zip(self.views, crops)}, settled))

    def products(self, crops: dict[str, np.ndarray], settled=None) -> dict[str, np.ndarray]:
        """By view name, of the views in ``crops`` ([N, h, w, 3] each): [N, 52], the product of
        that view's nets' card probabilities, as :meth:`probabilities` spares them (``settled``
        sees the first nets of every view given)."""
        blobs = {name: cv2.dnn.blobFromImages(list(c), 1 / 255.0, swapRB=True) for name, c in crops.items()}
        rows = np.arange(len(next(iter(crops.values()))))
        with self._lock:
            products = {name: self._product(self.stages[0], name, blob) for name, blob in blobs.items()}
            if settled is not None:
                rows = rows[~settled(combined(products))]
            for stage in self.stages[1:]:
                for name, blob in blobs.items():
                    if len(rows):
                        products[name][rows] *= self._product(stage, name, blob[rows])
        return products

    @staticmethod
    def _product(stage: dict, view: str, blob: np.ndarray) -> np.ndarray:
        if view not in stage:  # no net of this view in this stage
            return np.ones((len(blob), len(DETECTOR_CLASSES)))
        return np.array(stage[view].run(blob), np.float64).reshape(len(blob), len(DETECTOR_CLASSES))


def combined(products: dict[str, np.ndarray]) -> np.ndarray:
    """[N, 52]: the normalised product of the views' ``products`` (:meth:`CornerClassifier.products`)."""
    p = np.prod(list(products.values()), 0)
    return (p / np.maximum(p.sum(1, keepdims=True), np.finfo(np.float64).tiny)).astype(np.float32)


def probability(value, what: str) -> float:
    """``value`` as a probability in (0, 1], else a ConfigError naming ``what``."""
    try:
        number = float(value)
    except ValueError:
        number = -1.0
    if not 0 < number <= 1:
        raise ConfigError(f"{what}: expected a probability above 0 and at most 1, got {value!r}")
    return number


def _view_stages(path: Path, views: list[str]) -> list[dict[str, bytes]]:
    """The classifier's graph cut into parts run one after the other, each view apart: per output
    (``cards``, each view's first net; ``cards.more``, the ensemble's other nets), by view name, a
    serialised graph from that view's crops to the product of its nets' card probabilities. The
    outputs' own product over views is taken outside, so that a look changing one view's crops
    (:func:`zoomed_looks`) runs that view's nets alone."""
    import onnx

    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))  # the cut needs its tensors' shapes
    outputs = [o.name for o in model.graph.output]
    if outputs not in (["cards"], ["cards", "cards.more"]):
        raise ConfigError(f"{path}: a corner classifier's outputs are cards (and cards.more), not {', '.join(outputs)}")
    producers = {out: node for node in model.graph.node for out in node.output}
    stages = []
    for output in outputs:
        by_view: dict[str, list[str]] = {}
        for tensor in _multiplied(producers, output, path):
            by_view.setdefault(_view_of(producers, tensor, views, path), []).append(tensor)
        stages.append({view: _product_graph(model, view, tensors) for view, tensors in by_view.items()})
    return stages


def _multiplied(producers: dict, output: str, path: Path) -> list[str]:
    """The nets' card probabilities whose normalised product is ``output`` (the export's
    stack, ReduceProd and Div: cornertrain._Exported)."""

    def made_by(name: str, op: str):  # the node computing ``name`` where it is an ``op``, else None
        node = producers.get(name)
        return node if node is not None and node.op_type == op else None

    divide = made_by(output, "Div")
    product = divide and made_by(divide.input[0], "ReduceProd")
    concat = product and made_by(product.input[0], "Concat")  # the nets' probabilities stacked, or one alone
    pieces = [made_by(name, "Unsqueeze") for name in (concat.input if concat else product.input[:1] if product else [])]
    if not pieces or not all(pieces):
        raise ConfigError(f"{path}: {output} is not the normalised product of its nets' card probabilities")
    return [piece.input[0] for piece in pieces]


def _view_of(producers: dict, tensor: str, views: list[str], path: Path) -> str:
    """The one view whose crops ``tensor`` is computed from."""
    seen, todo, found = set(), [tensor], set()
    while todo:
        name = todo.pop()
        if name in views:
            found.add(name)
        elif name not in seen and name in producers:
            seen.add(name)
            todo.extend(producers[name].input)
    if len(found) != 1:
        raise ConfigError(f"{path}: a net reads the crops of {', '.join(sorted(found)) or 'no view'}, not of one view")
    return found.pop()


def _product_graph(model, view: str, tensors: list[str]) -> bytes:
    """The part of ``model`` from ``view``'s crops to the product of ``tensors`` (output ``product``)."""
    import onnx
    from onnx.utils import Extractor

    part = Extractor(model).extract_model([view], tensors)
    last = tensors[0]
    for k, tensor in enumerate(tensors[1:]):
        part.graph.node.append(onnx.helper.make_node("Mul", [last, tensor], [f"product.{k}"]))
        last = f"product.{k}"
    part.graph.node.append(onnx.helper.make_node("Identity", [last], ["product"]))
    del part.graph.output[:]
    part.graph.output.append(onnx.helper.make_tensor_value_info("product", onnx.TensorProto.FLOAT, ["n", len(DETECTOR_CLASSES)]))
    return part.SerializeToString()


def zoomed_looks(classifier: CornerClassifier, views: list[RackCorners], photo: np.ndarray, offset_px,
                 slots: np.ndarray, first: dict[str, np.ndarray], zooms) -> np.ndarray:
    """[len(slots), 52]: the card probabilities of ``slots`` from the first look (``first``, every
    net's products by view: :meth:`CornerClassifier.products`) and from looks with the index view's
    crop scaled by each of ``zooms`` (the other views' products as they were), their geometric mean.
    A deck's index larger or placed lower than the crop expects (nicu's ace, its suit cut off) is
    whole in a wider crop; a card the nets are sure of in one look only is less sure (held-out
    calibration deals: of 58,500 slots, 4 read alone and wrong at the ensemble's bar with one look,
    1 with these; MODEL_CARD.md)."""
    logs = [np.log(np.maximum(combined(first), 1e-12))]
    index = next((view for view in views if view.view is INDEX_VIEW), None)
    if index is not None and len(zooms):
        crops = np.concatenate([index.crops(photo, offset_px, slots, zoom) for zoom in zooms])
        looks = np.split(classifier.products({INDEX_VIEW.name: crops})[INDEX_VIEW.name], len(zooms))
        logs += [np.log(np.maximum(combined({**first, INDEX_VIEW.name: look}), 1e-12)) for look in looks]
    p = np.exp(np.mean(logs, 0))
    return p / p.sum(1, keepdims=True)


def slot_boxes(candidates: Detections, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per slot (13): the detector's most confident box there and its card (-1 where none)."""
    boxes, cards = np.full(13, -1, np.int64), np.full(13, -1, np.int64)
    for slot in range(13):
        here = np.flatnonzero(slots == slot)
        if len(here):
            boxes[slot] = here[np.argmax(candidates.scores[here])]
            cards[slot] = candidates.classes[boxes[slot]]
    return boxes, cards


def agreed(probs: np.ndarray, detector_cards: np.ndarray, sure: float) -> np.ndarray:
    """Per slot: the classifier's best card is the detector's card there, at least ``sure``."""
    return (probs.argmax(1) == detector_cards) & (probs.max(1) >= sure)


@dataclass(frozen=True)
class Seconded:
    """Where the detector's second stage, the box classifier reading the detector's own box at a
    slot, reads the corner classifier's card there at least ``sure``: the corner classifier's bars
    to read that card against the detector (``alone``, ``veto``), in place of its own; where it reads
    another card surely (``objects``), no card is read there."""
    sure: float = 1.0
    alone: float = 1.0
    veto: float = 0.0
    # a card read against the detector is refused where the box classifier reads yet another card
    # there at least this sure (1: only where it is certain)
    objects: float = 1.0


def _shares_rank_or_suit(card: int, others) -> bool:
    name = DETECTOR_CLASSES[card]
    return any(DETECTOR_CLASSES[o][:-1] == name[:-1] or DETECTOR_CLASSES[o][-1] == name[-1] for o in others)


def arbitrate(candidates: Detections, slots: np.ndarray, probs: np.ndarray, sure: float,
              alone: float = 1.0, veto: float = 1.0, seconds: np.ndarray | None = None,
              seconded: Seconded = Seconded(), suit: float = 0.0,
              faces: FaceReads | None = None) -> tuple[np.ndarray, np.ndarray, str | None]:
    """The corner classifier reads each slot: its best card, taken where the detector's own (most
    confident) card at that corner is the same and the classifier at least ``sure``; else alone,
    when at least ``alone`` probable (``alone`` 1: never) and, where the detector read another
    card, giving that card at most ``veto`` (a detector sure of the right card is often there when
    the classifier is wrong). Where the box classifier's read of the detector's box (``seconds``,
    [13, 52] by slot) seconds the classifier's card, ``seconded``'s bars stand for those two. A
    slot with no index found is read only where the crops are registered on the indices of most
    slots (REGISTERED_SLOTS). Returns per slot (13, slot order) the card and the detector's most
    confident box there (-1 where it found none), and None, or what was wrong. A card read against the
    detector is refused where the box classifier surely reads another (``seconded.objects``), and one
    of the detector's rank in another suit needs the classifier at least ``suit`` sure. Where the
    deck's own faces read a slot surely (``faces.sure``; :mod:`.faces`), the classifier's card must
    be theirs, else nothing is read, except where the classifier doubts (below); they never read a
    card against a classifier that is sure (sure faces read a 10D as a 10H against a classifier that
    was right: MODEL_CARD.md, session 24). Where they read it less surely
    but still at their bar to second another reader (``faces.seconding``), their card stands as if
    the detector had read it too where it is the classifier's, and is read against the classifier
    where it is the detector's card and the classifier gives it more than ``veto``, too much to read
    its own card alone: two readers of different parts of the card against one that doubts. Where
    the classifier is that sure of its card, the faces and the detector were both wrong together
    (bellot's 10H read as 9H, the classifier's 10H at 1.00). A card read against the detector
    must share its rank or its suit with the detector's card or the faces' best, however unsure:
    where the three agree on nothing, glare has hidden the index (MODEL_CARD.md, session 25). Where
    the detector found no index, the faces at their bar to second read their card against a
    classifier that gives it more than ``veto``, and sure faces read theirs against a classifier less
    sure of its own than FACES_OVER_DOUBT, never against a surer one (sure faces read a bellot 10S as 8S
    against a classifier at 0.79); and a card the detector and
    the classifier agree on, where the faces match another best that disputes it (``faces.disputed``),
    needs the classifier at ``alone`` (MODEL_CARD.md, sessions 26-27 and 40)."""
    cards, (boxes, detector_cards) = probs.argmax(1), slot_boxes(candidates, slots)
    registered = len(np.unique(slots)) >= REGISTERED_SLOTS
    confirmed = agreed(probs, detector_cards, sure)
    if faces is not None:
        rows = np.arange(len(probs))
        read = faces.seconding  # another card than the classifier's, to which it gives more than veto:
        doubted = (read >= 0) & (read != cards) & (probs[rows, np.maximum(read, 0)] > veto)
        outvoted = doubted & (read == detector_cards)
        unseen = doubted & (detector_cards < 0) & registered
        cards = np.where(outvoted | unseen, read, cards)
        doubting = ((faces.sure >= 0) & (faces.sure != cards) & (detector_cards < 0) & registered
                    & (probs[rows, cards] < FACES_OVER_DOUBT))
        cards = np.where(doubting, faces.sure, cards)
        for objection in (faces.sure,) if faces.objecting is None else (faces.sure, faces.objecting):
            for slot in np.flatnonzero((objection >= 0) & (objection != cards)):
                return cards, boxes, (f"slot {slot}: the deck's own faces read {DETECTOR_CLASSES[objection[slot]]}, "
                                      f"the corner check reads {DETECTOR_CLASSES[cards[slot]]} ({probs[slot, cards[slot]]:.2f})")
        disputed = faces.best != cards if faces.disputed is None else faces.disputed & (faces.best != cards)
        for slot in np.flatnonzero(confirmed & disputed & (probs[rows, cards] < alone)):
            return cards, boxes, (f"slot {slot}: the detector and the corner check read {DETECTOR_CLASSES[cards[slot]]} "
                                  f"({probs[slot, cards[slot]]:.2f} < {alone:.2f} to read it alone), the deck's own faces "
                                  f"match {DETECTOR_CLASSES[faces.best[slot]]} best")
        confirmed |= outvoted | unseen | doubting | agreed(probs, faces.seconding, sure)
    for slot in np.flatnonzero(~confirmed):
        best, seen = int(cards[slot]), int(detector_cards[slot])
        p = float(probs[slot, best])
        second = seen >= 0 and seconds is not None and agreed(seconds[slot:slot + 1], cards[slot:slot + 1], seconded.sure)[0]
        bar, most, by = (seconded.alone, seconded.veto, ", seconded by the box classifier") if second else (alone, veto, "")
        sure_alone = bar < 1 and p >= bar
        if seen < 0 and not (registered and sure_alone):
            return cards, boxes, f"slot {slot}: no corner index found"
        if p < sure:
            return cards, boxes, f"slot {slot}: the corner check is unsure ({DETECTOR_CLASSES[best]} {p:.2f} < {sure:.2f})"
        if seen < 0:
            continue  # sure enough alone where no index was found
        if not sure_alone:
            return cards, boxes, (f"slot {slot}: the detector read {DETECTOR_CLASSES[seen]}, the corner check reads "
                                  f"{DETECTOR_CLASSES[best]} ({p:.2f} < {bar:.2f} to read it alone{by})")
        if probs[slot, seen] > most:
            return cards, boxes, (f"slot {slot}: the detector read {DETECTOR_CLASSES[seen]}, the corner check reads "
                                  f"{DETECTOR_CLASSES[best]} ({p:.2f}{by}) but gives {DETECTOR_CLASSES[seen]} "
                                  f"{probs[slot, seen]:.3f} > {most:.3f}")
        if p < suit and DETECTOR_CLASSES[best][:-1] == DETECTOR_CLASSES[seen][:-1]:
            return cards, boxes, (f"slot {slot}: the detector read {DETECTOR_CLASSES[seen]}, the corner check reads "
                                  f"{DETECTOR_CLASSES[best]} ({p:.3f} < {suit:.3f} to change the suit{by})")
        other = best if seconds is None else int(seconds[slot].argmax())  # the box classifier's card there
        if other != best and seconds[slot, other] >= seconded.objects:
            return cards, boxes, (f"slot {slot}: the detector read {DETECTOR_CLASSES[seen]}, the corner check reads "
                                  f"{DETECTOR_CLASSES[best]} ({p:.2f}), the box classifier {DETECTOR_CLASSES[other]} "
                                  f"({seconds[slot, other]:.2f} >= {seconded.objects:.2f})")
        if faces is not None and not _shares_rank_or_suit(best, (seen, int(faces.best[slot]))):
            return cards, boxes, (f"slot {slot}: the detector read {DETECTOR_CLASSES[seen]}, the corner check reads "
                                  f"{DETECTOR_CLASSES[best]} ({p:.2f}), the deck's own faces match "
                                  f"{DETECTOR_CLASSES[faces.best[slot]]} best: no two agree on its rank or suit")
    for card in np.unique(cards):
        twice = np.flatnonzero(cards == card)
        if len(twice) > 1:
            return cards, boxes, f"{DETECTOR_CLASSES[card]} read in slots {twice[0]} and {twice[1]}"
    return cards, boxes, None

