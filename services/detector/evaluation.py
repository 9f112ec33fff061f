"""``poker-detector eval``: the raw detector's mAP on a YOLO-format dataset (no rack filters),
and the exact-13 read rate on seeded twin rack photos (filters and acceptance rule included)."""
from __future__ import annotations

import json
import re
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from services.core import optics
from services.core.config import CellConfig, DetectorConfig
from .dataset import load_dataset
from .inference import Model
from .metrics import Evaluator

HOLDOUT_SEED = 777_000  # never used for training data
_CARD_OR_NUMBER = re.compile(r"\b(?:(?:[2-9]|10|[AJQK])[SHDC]|\d+(?:\.\d+)?)\b")


def problem_kind(problem: str) -> str:
    """A refused read's problem with its slot, cards and figures left out, to count alike ones
    together: "slot 3: the corner check is unsure (9H 0.91 < 0.97)" -> "the corner check is unsure (X X < X)"."""
    return _CARD_OR_NUMBER.sub("X", re.sub(r"^slot \d+: ", "", problem))


def evaluate_dataset(model: Model, items, confidence: float = 0.1, progress: bool = True) -> dict:
    """mAP@0.5, mAP@0.5:0.95, precision and recall at ``confidence``, worst classes, confusions."""
    ev = Evaluator(confidence=confidence)
    for k, item in enumerate(items):
        image = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
        dets = model.detect(image, confidence=0.001, iou=0.45)
        keep = np.argsort(-dets.scores)[:300]
        ev.add(dets.boxes[keep], dets.scores[keep], dets.classes[keep], item.boxes, item.classes,
               item.hidden_boxes, item.hidden_classes)
        if progress and (k + 1) % max(1, len(items) // 20) == 0:
            print(f"\revaluating {k + 1}/{len(items)}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return ev.summary()


def items_by_deck(folder: str | Path, items) -> dict[str, list]:
    """A dataset's items grouped by the deck named for each image in its ``decks.txt`` (written by
    ``poker-detector synth``); empty when the folder has none."""
    path = Path(folder) / "decks.txt"
    if not path.exists():
        return {}
    deck_of = dict(line.split(" ", 1) for line in path.read_text().splitlines() if " " in line)
    groups: dict[str, list] = {}
    for item in items:
        groups.setdefault(deck_of.get(item.image.name, "?"), []).append(item)
    return groups


def rack_read_rate(model: Model, photos: int, seed: int, attempts: int = 3, config: CellConfig | None = None,
                   deck: str | None = None, light: bool = True, progress: bool = True) -> dict:
    """:func:`rack_read_rates` of one reader: ``model`` with ``config``'s corner check."""
    from .service import RackReader

    config = config or CellConfig()
    return rack_read_rates({"reader": RackReader(config, model)}, photos, seed, attempts, config, deck, light,
                           progress)["reader"]


def rack_read_rates(readers: dict, photos: int, seed: int, attempts: int = 3, config: CellConfig | None = None,
                    deck: str | None = None, light: bool = True, progress: bool = True,
                    highlights: bool = False) -> dict[str, dict]:
    """On ``photos`` seeded random deals in the twin's rack (faces of ``deck``, default the
    config's; cards sitting as real ones do; random light and optics with ``light``): how often
    each of ``readers`` (name -> RackReader) reads the 13 cards exactly right from the first
    photo, and within ``attempts`` photos (nudging the camera as the conductor does), and how often
    it accepted a wrong read (each named: deal, photo, slot, card read, card there), and why it refused
    first photos (``first_refusals``: :func:`problem_kind` -> count, most first). With ``highlights``,
    each first photo also has a lamp's highlight over the index of one or two of its slots
    (:func:`highlight_points`, :func:`.optics.glare_over`); the nudged photos after it moved the
    camera off the lamp's reflection. Every reader sees the same photos, and each deal's photos come
    from its own generator (``seed``, deal number), so a deal is the same whichever other readers ran
    and however many photos they took."""
    from services.core.cell import NUDGES
    from sim.photos import nudged_camera
    from services.core.decks import resolve_deck
    from sim.twin import Twin
    from .faces import index_centre_mm

    config = config or CellConfig()
    faces = resolve_deck(deck or config.sim.deck)
    twin = Twin(config)
    index_pixels = twin.geometry.slot_index_pixels(config.camera.intrinsics, index_centre_mm(faces))
    tallies = {name: {"first": 0, "within": 0, "wrong": 0, "times": [], "failures": [], "wrong_reads": [],
                     "first_refusals": Counter()} for name in readers}
    if progress and len(readers) > 1:  # the progress line numbers them: long names would wrap it
        print("readers: " + "; ".join(f"{n}. {name}" for n, name in enumerate(readers, 1)), file=sys.stderr)
    try:
        for k in range(photos):
            rng = np.random.default_rng([seed, k])
            cards = twin.deal(seed=int(rng.integers(1 << 31)), deck=faces)
            twin.fill_rack(cards, rng)
            truth = {slot: str(card) for slot, card in enumerate(cards)}
            shots: list[np.ndarray] = []

            def shot(attempt: int) -> np.ndarray:  # each attempt's photo, taken once for every reader
                while len(shots) <= attempt:
                    photo = twin.render(nudged_camera(twin.geometry, NUDGES[len(shots) % len(NUDGES)]))
                    points = highlight_points(rng, index_pixels) if highlights and not shots else ()
                    shots.append(optics.realistic(rng, photo, highlights_at=points) if light else photo)
                return shots[attempt]

            for name, reader in readers.items():
                _score_deal(reader, shot, truth, attempts, tallies[name], k)
            if progress:
                print(f"\rrack photos {k + 1}/{photos}: " + "; ".join(
                    f"{n}. first {t['first']}, within {attempts} {t['within']}, wrong {t['wrong']}"
                    for n, t in enumerate(tallies.values(), 1)), end="", file=sys.stderr, flush=True)
    finally:
        twin.close()
    if progress:
        print(file=sys.stderr)
    return {name: {"photos": photos, "deck": faces.name, "first_photo_rate": t["first"] / photos,
                   f"within_{attempts}_rate": t["within"] / photos, "wrong_accepted": t["wrong"],
                   "read_ms_median": round(float(np.median(t["times"])) * 1e3, 1), "failures": t["failures"][:10],
                   "wrong_reads": t["wrong_reads"], "first_refusals": dict(t["first_refusals"].most_common())}
            for name, t in tallies.items()}


def highlight_points(rng: np.random.Generator, index_pixels: np.ndarray) -> np.ndarray:
    """[1 or 2, 2]: within 10 pixels of the index (``index_pixels``, [13, 2]) of one or two random slots."""
    slots = rng.choice(13, int(rng.integers(1, 3)), replace=False)
    return index_pixels[slots] + rng.uniform(-10, 10, (len(slots), 2))


def _score_deal(reader, shot, truth: dict, attempts: int, tally: dict, deal: int) -> None:
    for attempt in range(attempts):
        photo = shot(attempt)  # rendered outside the timing: the first reader to ask renders it
        t = time.perf_counter()
        reply, _ = reader.read(photo)
        tally["times"].append(time.perf_counter() - t)
        if not reply["ok"]:
            if attempt == 0:
                tally["first_refusals"][problem_kind(reply["problem"])] += 1
            if attempt == attempts - 1:
                tally["failures"].append(reply["problem"])
            continue
        read = {c["slot"]: c for c in reply["cards"]}
        if {slot: c["card"] for slot, c in read.items()} != truth:
            tally["wrong"] += 1
            tally["wrong_reads"].append(f"deal {deal}, photo {attempt + 1}: " + ", ".join(
                f"slot {slot} read {c['card']} (confidence {c['confidence']:.2f}"
                + (f", corner check {c['corner']['p']:.2f}" if "corner" in c else "") + f"), is {truth.get(slot)}"
                for slot, c in sorted(read.items()) if truth.get(slot) != c["card"]))
            return
        tally["first"] += attempt == 0
        tally["within"] += 1
        return


def evaluate_command(args) -> int:
    model = Model(args.model)
    result: dict = {"model": str(args.model)}
    if args.boxes:
        from .boxes import BoxClassifier, TwoStage

        model = TwoStage(model, BoxClassifier(args.boxes))
        result["box_classifier"] = str(model.boxes.path)
    if args.data:
        result["dataset"] = str(args.data)
        items = load_dataset(args.data)
        result.update(evaluate_dataset(model, items, DetectorConfig().confidence, not args.json))
        result["decks"] = {name: evaluate_dataset(model, group, DetectorConfig().confidence, False)["map50"]
                           for name, group in sorted(items_by_deck(args.data, items).items())}
    else:
        from .synthetic import write_yolo_dataset

        with tempfile.TemporaryDirectory() as tmp:
            write_yolo_dataset(Path(tmp), args.holdout, HOLDOUT_SEED, progress=not args.json)
            result["dataset"] = f"held-out synthetic scenes ({args.holdout}, seed {HOLDOUT_SEED})"
            result.update(evaluate_dataset(model, load_dataset(tmp), DetectorConfig().confidence, not args.json))
        if args.rack_photos:
            result["rack"] = rack_read_rate(Model(args.rack_model), args.rack_photos, args.seed, deck=args.rack_deck,
                                            progress=not args.json)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['dataset']}: {result['images']} images, {result['boxes']} boxes"
          + (f" (each box read again by {result['box_classifier']})" if "box_classifier" in result else ""))
    print(f"  mAP@0.5 {result['map50']:.4f}   mAP@0.5:0.95 {result['map50_95']:.4f}   "
          f"precision {result['precision']:.4f}   recall {result['recall']:.4f} (confidence {result['confidence']})")
    print("  worst classes: " + ", ".join(f"{w['class']} {w['ap50']:.3f}" for w in result["worst_classes"]))
    if result["confused_pairs"]:
        print("  most confused: " + ", ".join(f"{p['truth']}->{p['predicted']} x{p['count']}" for p in result["confused_pairs"]))
    for name, map50 in result.get("decks", {}).items():
        print(f"  deck {name}: mAP@0.5 {map50:.4f}")
    if "rack" in result:
        r = result["rack"]
        print(f"twin rack photos ({r['photos']}, deck {r['deck']}): 13 cards read right from the first photo {r['first_photo_rate']:.1%}, "
              f"within 3 photos {r['within_3_rate']:.1%}, wrong reads accepted {r['wrong_accepted']}, "
              f"median read {r['read_ms_median']} ms")
    return 0

