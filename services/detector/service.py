"""The detector service: ``{prefix}/detector/@cmd/detect`` takes a JPEG (an empty payload asks
the camera for one) and answers the 13 cards with their boxes, confidences and rack slots, or
what was wrong; the annotated photo is written and published on ``{prefix}/detector/annotated``.
``{prefix}/detector/@cmd/load`` swaps the model in a running cell, once the new one has read a
check photo (the given one, else the last rack photo)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import zenoh

from services.core.images import decode_image
from services.core.cards import DETECTOR_CLASSES
from services.core.cell import Geometry
from services.core.cli import run_service
from services.core.config import CellConfig
from services.core.decks import resolve_deck
from services.core.errors import BadRequest, DetectionFailed
from services.core.zservice import Binary, Client, Service
from .annotate import annotate
from .boxes import SHIPPED_BOXES, BoxClassifier
from .corners import (SHIPPED_ENSEMBLE, CornerClassifier, RackCorners, Seconded, agreed, arbitrate, combined, rank_redness,
                      red_black_reads, registration, slot_boxes, zoomed_looks)
from .decode import Detections
from .faces import FaceReader
from .filters import RackRead, assign_slots, in_bands, one_per_corner, read_rack
from .inference import SHIPPED_DECKS_RACK_MODEL, Model
from .pips import PipsReader, pips_path

STRIP_MARGIN = 0.06  # of the photo's height, above and below each row's band: half an index and more


def row_strips(bands, height: float, margin: float = STRIP_MARGIN) -> list[tuple[float, float]]:
    """The horizontal strips of the photo (top, bottom; camera pixels) that hold the rows'
    indices: each band widened by ``margin``, overlapping strips merged, top to bottom."""
    strips: list[tuple[float, float]] = []
    for lo, hi in sorted(bands):
        top, bottom = max(0.0, lo - margin * height), min(float(height), hi + margin * height)
        if strips and top <= strips[-1][1]:
            strips[-1] = (strips[-1][0], max(strips[-1][1], bottom))
        else:
            strips.append((top, bottom))
    return strips


class RackReader:
    """Model + the paper's filters + the cell geometry + the corner classifier (seconded by the
    box classifier, and by the deck's own faces where the cell knows its deck): a rack photo in,
    the 13 cards out.
    Only the rows' strips of the photo go to the model, stacked into one image: the rest of
    the photo holds no index the filters would keep."""

    def __init__(self, config: CellConfig, model: Model | None = None, corners: CornerClassifier | None = None,
                 boxes: BoxClassifier | None = None, faces: FaceReader | None = None):
        self.config = config
        settings = config.detector
        self.model = model or Model(settings.model or SHIPPED_DECKS_RACK_MODEL, runtime=settings.runtime)
        self.corner_classifier = corners or (None if settings.corners == "off" else
                                             CornerClassifier(settings.corners or SHIPPED_ENSEMBLE, settings.corner_runtime))
        self.boxes = boxes or (None if settings.boxes == "off" or self.corner_classifier is None else
                               BoxClassifier(settings.boxes or SHIPPED_BOXES, settings.corner_runtime))
        self.seconded = Seconded(settings.box_sure, settings.seconded_alone, settings.seconded_veto, settings.box_objects)
        # how sure the classifier must be to read a card against the detector: the config's, or the classifier's own
        self.corner_alone = None if self.corner_classifier is None else (
            self.corner_classifier.alone if settings.corner_alone is None else settings.corner_alone)
        self.suit_alone = None if self.corner_classifier is None else (
            self.corner_classifier.suit if settings.suit_alone is None else settings.suit_alone)
        geometry = Geometry(config.cell)
        intrinsics = config.camera.intrinsics
        self.corners = RackCorners(geometry, intrinsics)  # where an index unseen is shown
        self.views = [RackCorners(geometry, intrinsics, v) for v in self.corner_classifier.views] if self.corner_classifier else []
        self.slot_pixels = geometry.slot_index_pixels(intrinsics)
        self.bands = list(settings.y_bands) or geometry.index_bands(intrinsics)
        rows = config.calibration.camera_to_base
        self.camera_to_base = np.array(rows) if rows else None
        self.intrinsics = intrinsics
        self.faces = faces or (FaceReader(resolve_deck(settings.deck), geometry, intrinsics)
                               if settings.deck and self.corner_classifier else None)
        self.pips = None if settings.pips == "off" or self.corner_classifier is None else PipsReader(
            CornerClassifier(pips_path(settings.pips), settings.corner_runtime), geometry, intrinsics)
        self.strips = row_strips(self.bands, intrinsics.height)

    def detect(self, image: np.ndarray) -> Detections:
        """Detections in camera pixels (``image`` may be any size of the camera's aspect)."""
        dets = self._detect_strips(image)
        dets.boxes = dets.boxes * np.array([self.intrinsics.width / image.shape[1], self.intrinsics.height / image.shape[0]] * 2,
                                           np.float32)
        return dets

    def _detect_strips(self, image: np.ndarray) -> Detections:
        """Detections in the photo's pixels from the stacked strips of ``image``."""
        sy = image.shape[0] / self.intrinsics.height
        # whole strips of whole pixels: two 192-pixel strips stack to 384 rows, which the letterbox
        # halves exactly for the 192 x 640 rack model (an exact halving resizes about 15x faster)
        spans = []
        for top, bottom in self.strips:
            start = round(top * sy)
            spans.append((start, min(image.shape[0], start + round((bottom - top) * sy))))
        dets = self.model.detect(np.vstack([image[a:b] for a, b in spans]), self.config.detector.confidence,
                                 self.config.detector.nms_iou)
        starts = np.cumsum([0] + [b - a for a, b in spans])  # where each strip begins in the stack
        centre = (dets.boxes[:, 1] + dets.boxes[:, 3]) / 2
        strip = np.clip(np.searchsorted(starts, centre, side="right") - 1, 0, len(spans) - 1)
        shift = np.array([a for a, _ in spans], np.float32)[strip] - starts[strip]
        dets.boxes = dets.boxes + np.stack([np.zeros_like(shift), shift] * 2, 1).astype(np.float32)
        return dets

    def _second_look(self, image: np.ndarray, dets: Detections) -> tuple[RackRead, np.ndarray]:
        """The read decided with the corner classifier: the crops placed by the geometry,
        registered on the detector's boxes (one a corner), and each slot's card the classifier's
        (:func:`arbitrate`). A card the classifier read alone carries its probability as its
        confidence, and the crop's box where the detector found no index. Returns the read and the
        classifier's [13, 52] card probabilities by slot."""
        candidates = in_bands(dets, self.bands)
        slots = assign_slots(candidates, self.slot_pixels)
        corners = one_per_corner(candidates)
        centres = (corners.boxes[:, :2] + corners.boxes[:, 2:]) / 2
        corner_slots = assign_slots(corners, self.slot_pixels)
        offset = registration(centres, corner_slots, self.slot_pixels)
        settings = self.config.detector
        slot_box, detector_cards = slot_boxes(candidates, slots)
        products = self.corner_classifier.products(  # slots the first nets and the detector agree on, surely
            {view.view.name: view.crops(image, offset) for view in self.views},
            settled=lambda p: agreed(p, detector_cards, settings.corner_settled))
        probs = combined(products)
        contested = np.flatnonzero(~agreed(probs, detector_cards, settings.corner_sure))
        if len(contested) and settings.corner_zooms:  # a second look at the slots the detector does not confirm
            probs[contested] = zoomed_looks(self.corner_classifier, self.views, image, offset, contested,
                                            {name: p[contested] for name, p in products.items()}, settings.corner_zooms)
        faces = None if self.faces is None else self.faces.reads(image, centres, corner_slots, probs.argmax(1))
        cards, boxes, problem = arbitrate(candidates, slots, probs, settings.corner_sure, self.corner_alone,
                                         settings.corner_veto, self._seconds(image, candidates, slot_box, detector_cards, probs),
                                         self.seconded, self.suit_alone, faces)
        if problem is None and settings.ink_check:
            problem = self._ink_problem(image, candidates, boxes, cards)
        if problem is None and self.pips is not None:
            alone = boxes < 0
            if faces is not None:  # the deck's own faces, at their bar to second, witness the card they match
                alone &= faces.seconding != cards
            problem = self.pips.objection(image, offset, cards, settings.pips_sure, alone, settings.alone_washed,
                                          settings.pips_rank_sure)
        if problem is None:  # each card in the detector's box, or the crop's where it found none
            read = Detections(np.zeros((13, 4), np.float32), probs[np.arange(13), cards], cards)
            seen = np.flatnonzero(boxes >= 0)
            read.boxes[seen] = candidates.boxes[boxes[seen]]
            for slot in np.flatnonzero(boxes < 0):
                read.boxes[slot] = self.corners.box(image, slot, offset)
            same = seen[candidates.classes[boxes[seen]] == cards[seen]]
            read.scores[same] = candidates.scores[boxes[same]]
            return RackRead(read, np.arange(13), True, None), probs
        seen = read_rack(dets, self.bands, self.slot_pixels)  # the detector's own read, to show with the problem
        return RackRead(seen.dets, seen.slots, False, problem), probs

    def _to_photo(self, image: np.ndarray) -> np.ndarray:
        """The scale (x1 y1 x2 y2) from the camera's pixels, the detector's boxes, to ``image``'s."""
        return np.array([image.shape[1] / self.intrinsics.width, image.shape[0] / self.intrinsics.height] * 2, np.float32)

    def _ink_problem(self, image: np.ndarray, candidates: Detections, boxes: np.ndarray, cards: np.ndarray) -> str | None:
        """What is wrong with a read whose black card has a rank inked as red as the photo's hearts (None: nothing)."""
        seen = boxes >= 0
        redness = np.full(13, np.nan)
        redness[seen] = rank_redness(image, candidates.boxes[boxes[seen]] * self._to_photo(image))
        flagged = red_black_reads(cards, redness)
        if not flagged:
            return None
        slot = flagged[0]
        return (f"slot {slot}: read {DETECTOR_CLASSES[cards[slot]]}, but its rank is inked red ({redness[slot]:.2f}, "
                f"as the photo's hearts are)")

    def _seconds(self, image: np.ndarray, candidates: Detections, slot_box: np.ndarray, detector_cards: np.ndarray,
                 probs: np.ndarray) -> np.ndarray | None:
        """[13, 52] by slot: the box classifier's read of the detector's box there, on the slots
        where the detector's card and the corner classifier's do not agree (zeros elsewhere)."""
        if self.boxes is None:
            return None
        asked = np.flatnonzero(~agreed(probs, detector_cards, self.config.detector.corner_sure) & (slot_box >= 0))
        seconds = np.zeros_like(probs)
        seconds[asked] = self.boxes.probabilities(image, candidates.boxes[slot_box[asked]] * self._to_photo(image))
        return seconds

    def read(self, image: np.ndarray) -> tuple[dict, np.ndarray]:
        started = time.perf_counter()
        dets = self.detect(image)
        corner_probs = None
        if self.corner_classifier is None:
            result = read_rack(dets, self.bands, self.slot_pixels, self.config.detector.accept_confidence)
        else:
            result, corner_probs = self._second_look(image, dets)
        cards = []
        for box, score, cls, slot in zip(result.dets.boxes, result.dets.scores, result.dets.classes, result.slots):
            entry = {"card": DETECTOR_CLASSES[cls], "box": [round(float(v), 1) for v in box],
                     "confidence": round(float(score), 4), "slot": int(slot)}
            if corner_probs is not None:
                best = int(corner_probs[slot].argmax())
                entry["corner"] = {"card": DETECTOR_CLASSES[best], "p": round(float(corner_probs[slot, best]), 4)}
            if self.camera_to_base is not None:
                cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
                bx, by, _ = self.camera_to_base @ np.array([cx, cy, 1.0])
                entry["base"] = [round(float(bx), 1), round(float(by), 1)]
            cards.append(entry)
        cards.sort(key=lambda c: c["slot"])
        reply = {"ok": result.ok, "cards": cards, "problem": result.problem,
                 "ms": round((time.perf_counter() - started) * 1e3, 1)}
        to_photo = self._to_photo(image)
        return reply, annotate(image, [{**c, "box": (np.array(c["box"]) * to_photo).tolist()} for c in cards],
                               result.problem)


@dataclass(frozen=True)
class LoadRequest:
    model: str = ""  # an ONNX detector the service can read ("": keep the one in use)
    corners: str = ""  # an ONNX corner classifier ("": keep the one in use)
    boxes: str = ""  # an ONNX box classifier, the detector's second stage ("": keep the one in use)
    deck: str = ""  # the cell's deck folder, whose faces read the slots as well ("": keep the one in use, if any)
    check_photo: str | None = None  # an image to read with them first (default: the last rack photo)
    # or several (an enrolment's rack photos): the new models must read every one the models in use read
    check_photos: tuple[str, ...] = ()


class DetectorService:
    def __init__(self, session: zenoh.Session, config: CellConfig, reader: RackReader | None = None):
        self.config = config
        self.reader = reader or RackReader(config)
        self.client = Client(session, config.prefix)
        self.service = Service(session, config.prefix, "detector", {
            **self._models(), "confidence": config.detector.confidence, "bands": self.reader.bands,
            "detections": 0, "last": None})
        self.out = Path(config.detector.annotated_dir)
        self.count = 0
        self.last_photo: np.ndarray | None = None
        self.service.command("detect", self.detect, binary=True)
        self.service.command("load", self.load, LoadRequest)

    def _models(self) -> dict:
        classifier = self.reader.corner_classifier
        return {"model": str(self.reader.model.path), "input": list(self.reader.model.input_hw),
                "corners": str(classifier.path) if classifier else "off",
                "boxes": str(self.reader.boxes.path) if self.reader.boxes else "off",
                "deck": self.reader.faces.deck.source if self.reader.faces else "unknown"}

    def _check_photos(self, request: LoadRequest) -> list[np.ndarray]:
        photos = []
        for path in ([request.check_photo] if request.check_photo else []) + list(request.check_photos):
            photo = cv2.imread(path, cv2.IMREAD_COLOR)
            if photo is None:
                raise BadRequest(f"check photo {path}: not a readable image")
            photos.append(photo)
        return photos or ([self.last_photo] if self.last_photo is not None else [])

    def load(self, request: LoadRequest) -> dict:
        """Load the new detector, corner classifier, box classifier and/or deck faces, read the
        check photos with them, and only then use them: one check photo must be read; of several,
        every one the models in use read (and at least one)."""
        asked = request.model or request.corners or request.boxes or request.deck
        if not asked:
            raise BadRequest("load needs a model (a detector ONNX file), corners (a corner classifier ONNX file), "
                             "boxes (a box classifier ONNX file) or deck (a deck folder)")
        photos = self._check_photos(request)
        settings = self.config.detector  # a bad file below: bad_config, nothing changed
        model = Model(request.model, runtime=settings.runtime) if request.model else self.reader.model
        corners = (CornerClassifier(request.corners, settings.corner_runtime) if request.corners
                   else self.reader.corner_classifier)
        boxes = BoxClassifier(request.boxes, settings.corner_runtime) if request.boxes else self.reader.boxes
        faces = (FaceReader(resolve_deck(request.deck), Geometry(self.config.cell), self.config.camera.intrinsics)
                 if request.deck else self.reader.faces)
        reader = RackReader(self.config, model, corners, boxes, faces)
        blank = np.zeros((self.config.camera.intrinsics.height, self.config.camera.intrinsics.width, 3), np.uint8)
        checks = [reader.read(photo)[0] for photo in photos] or [reader.read(blank)[0]]
        needed = [True] * len(photos) if len(photos) == 1 else [self.reader.read(photo)[0]["ok"] for photo in photos]
        failed = [k for k, (check, need) in enumerate(zip(checks, needed)) if need and not check["ok"]]
        if photos and (failed or not any(c["ok"] for c in checks)):
            k = failed[0] if failed else 0
            raise DetectionFailed(f"{asked} could not read check photo {k + 1} of "
                                  f"{len(photos)} ({checks[k]['problem']}); the models in use stay")
        self.reader = reader
        self.service.update_state(**self._models())
        read = next((c for c in checks if c["ok"]), checks[0])
        return {**self._models(), "checked": len(photos), "cards": [c["card"] for c in read["cards"]], "ms": read["ms"]}

    def detect(self, payload: Binary) -> dict:
        if not payload.data:
            frame = self.client.call("camera", "capture", timeout=15.0)
            if not isinstance(frame, Binary):
                raise BadRequest("the camera did not answer with an image")
            payload = frame
        elif not payload.encoding.startswith("image/"):
            raise BadRequest(f"detect takes a JPEG (encoding image/jpeg), got {payload.encoding!r}")
        image = decode_image(payload.data, self.config.detector.max_image_pixels)
        reply, annotated = self.reader.read(image)
        self.last_photo = image
        self.count += 1
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / f"detect-{self.count:04d}.jpg"
        cv2.imwrite(str(path), annotated)
        ok, jpeg = cv2.imencode(".jpg", annotated, [cv2.IMWRITE_JPEG_QUALITY, 90])
        self.service.publish("annotated", Binary(jpeg.tobytes(), "image/jpeg", {"ok": reply["ok"], "problem": reply["problem"]}))
        reply["annotated"] = str(path)
        self.service.update_state(detections=self.count, last={"ok": reply["ok"], "problem": reply["problem"],
                                                                "cards": len(reply["cards"]), "ms": reply["ms"]})
        return reply

    def close(self) -> None:
        self.service.close()


def main(argv=None) -> int:
    return run_service("poker-detector", "card detector service", DetectorService, argv)
