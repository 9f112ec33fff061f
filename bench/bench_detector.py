"""The detector's figures, printed together:

- mAP@0.5 per deck on fresh scenes of the decks held out of every training stage, of the decks
  trained on, and of the drawn styles (and the drawn style never trained on), of the detector
  alone and with its second stage (each box read again by the box classifier, ``--boxes``);
- the 13-card read rate on twin rack photos of the held-out decks under random light (first
  photo, within three, wrong reads accepted);
- the time of one rack read on this CPU in OpenCV DNN and in ONNX Runtime on the same ONNX file
  (bare forward, and strips, letterbox, forward, NMS, filters and slots), and what the service
  pays per photo (JPEG decode, read, annotate, encode, write, publish);
- the shipped model's training wall time.

    python bench/bench_detector.py [--decks-dir ../shared/decks] [--scenes 100] [--photos 1000]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from services.core.config import CellConfig
from services.core.decks import resolve_deck
from services.detector.boxes import SHIPPED_BOXES, BoxClassifier, TwoStage
from services.detector.dataset import load_dataset
from services.detector.evaluation import evaluate_dataset, rack_read_rates
from services.detector.inference import RUNTIMES, SHIPPED_DECKS_MODEL, SHIPPED_DECKS_RACK_MODEL, Model, read_metadata
from services.detector.pips import PIPS_VIEW, SHIPPED_PIPS
from services.detector.service import RackReader
from services.detector.synthetic import write_yolo_dataset

ROOT = Path(__file__).resolve().parent.parent
HELD_OUT_DECKS = ("bellot", "nicu", "penguins", "spider", "warwick")  # never in any training stage
TRAINED_DECKS = ("aisleriot", "flying-high", "gdkcard-bonded", "gdkcard-bonded-fourcolor", "gpl", "knoll",
                 "konqi-modern", "oxymoron", "paris", "spaced", "standard", "sylly", "tksol", "xpat2-nox-large",
                 "xskat-french-large")
TRAINED_STYLES = ("classic", "modern", "serif", "bold")
HELD_OUT_STYLES = ("complex",)
SCENE_SEED = 880_000  # + the deck's position: seeds no training set used
WRONG_READS_SHOWN = 5  # per deck and reader: the detector alone accepts dozens


def wrong_read_lines(rates: dict) -> str:
    """The first WRONG_READS_SHOWN wrong reads of a reader's rack-read ``rates``, a line each."""
    return "".join(f"\n    accepted a wrong read: {w}" for w in rates["wrong_reads"][:WRONG_READS_SHOWN])


def refusal_line(kinds: dict) -> str:
    """A line of why first photos were refused (``first_refusals``, or their sum over decks), most first."""
    if not kinds:
        return ""
    return "\n    first photos refused: " + "; ".join(f"{n} x {kind}" for kind, n in
                                                  sorted(kinds.items(), key=lambda item: -item[1]))


def deck_spec(name: str, decks_dir: Path) -> str:
    return name if name in TRAINED_STYLES + HELD_OUT_STYLES + ("knoll", "sylly") else str(decks_dir / name)


def map_per_deck(readers: dict, names, decks_dir: Path, scenes: int, seed: int = SCENE_SEED) -> dict[str, dict[str, float]]:
    """mAP@0.5 of each of ``readers`` (name -> a detector or a TwoStage) per deck, on the same scenes
    (seeded ``seed`` + the deck's position in ``names``)."""
    out: dict[str, dict[str, float]] = {reader: {} for reader in readers}
    for k, name in enumerate(names):
        with tempfile.TemporaryDirectory() as tmp:
            write_yolo_dataset(Path(tmp), scenes, seed + k, (resolve_deck(deck_spec(name, decks_dir)),),
                               progress=False)
            items = load_dataset(tmp)
            for reader, model in readers.items():
                out[reader][name] = evaluate_dataset(model, items, progress=False)["map50"]
        print(f"\r  mAP@0.5 {name}: " + ", ".join(f"{r} {maps[name]:.4f}" for r, maps in out.items()) + " " * 20,
              file=sys.stderr, flush=True)
    return out


def print_table(title: str, maps: dict[str, float]) -> None:
    values = list(maps.values())
    print(f"{title}: mean {np.mean(values):.4f}, worst {min(values):.4f} ({min(maps, key=maps.get)})")
    print("    " + ", ".join(f"{name} {value:.3f}" for name, value in maps.items()))


def sample_photos(decks: list[str]) -> list[np.ndarray]:
    """A twin rack photo of each deck under random light."""
    from sim.photos import rack_photo
    from sim.twin import Twin

    twin = Twin(CellConfig())
    try:
        return [rack_photo(twin, np.random.default_rng(k), (resolve_deck(deck),)).photo for k, deck in enumerate(decks)]
    finally:
        twin.close()


def read_times(path: Path, photos: list[np.ndarray], runs: int = 60, other: str = "") -> dict:
    """Median ms on the same files, the runs interleaved, each run on the next of ``photos``: a
    whole rack read with the corner check for each pair of runtimes (detector, classifier) and
    without it for each detector runtime; the detector's bare forward and the classifier (every
    net) on 13 crops in each runtime; and a read checked by ``other``, another classifier, in the
    configured runtimes (where given)."""
    from services.detector.corners import SHIPPED_ENSEMBLE, CornerClassifier

    config = CellConfig()
    off = replace(config, detector=replace(config.detector, corners="off"))
    models = {r: Model(path, runtime=r) for r in RUNTIMES}
    classifiers = {r: CornerClassifier(SHIPPED_ENSEMBLE, r) for r in RUNTIMES}
    readers = {("checked", (rd, rc)): RackReader(config, models[rd], classifiers[rc]) for rd in RUNTIMES for rc in RUNTIMES}
    readers |= {("alone", rd): RackReader(off, models[rd]) for rd in RUNTIMES}
    if other:
        settings = config.detector
        readers[("other", "")] = RackReader(config, models[settings.runtime], CornerClassifier(other, settings.corner_runtime))
    blob = cv2.dnn.blobFromImage(np.zeros((*models[RUNTIMES[0]].input_hw, 3), np.uint8), 1 / 255.0, swapRB=True)
    crops = [np.zeros((13, *view.size_px[::-1], 3), np.uint8) for view in classifiers[RUNTIMES[0]].views]
    pips = {r: CornerClassifier(SHIPPED_PIPS, r) for r in RUNTIMES}
    pips_crops = [np.zeros((13, *PIPS_VIEW.size_px[::-1], 3), np.uint8)]

    def timed(step) -> float:
        t = time.perf_counter()
        step()
        return (time.perf_counter() - t) * 1e3

    steps = {**{key: (lambda photo, r=reader: r.read(photo)[0]["ms"]) for key, reader in readers.items()},  # not its picture
             **{("bare", r): (lambda _, m=m: timed(lambda: m.net.run(blob))) for r, m in models.items()},
             **{("corners", r): (lambda _, c=c: timed(lambda: c.probabilities(crops))) for r, c in classifiers.items()},
             **{("pips", r): (lambda _, c=c: timed(lambda: c.probabilities(pips_crops))) for r, c in pips.items()}}
    times: dict = {key: [] for key in steps}
    for run in range(runs):
        for key, step in steps.items():
            times[key].append(step(photos[run % len(photos)]))
    out: dict = {}
    for (kind, runtimes), values in times.items():
        out.setdefault(kind, {})[runtimes] = float(np.median(values))
    return out


def service_ms(photo: np.ndarray, runs: int = 30) -> float:
    """Median ms of the detector service's detect verb as a caller pays it, through Zenoh on
    loopback: JPEG decode, read, annotate, encode, write, publish, reply."""
    from services.core.config import ZenohConfig, ZenohMode
    from services.core.zservice import Binary, Client, open_session
    from services.detector.service import DetectorService

    jpeg = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    with tempfile.TemporaryDirectory() as tmp:
        config = CellConfig()
        config = replace(config, detector=replace(config.detector, annotated_dir=tmp))
        endpoint = "tcp/127.0.0.1:7461"
        router = open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,)))
        sessions = [open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))) for _ in range(2)]
        service = DetectorService(sessions[0], config)
        client = Client(sessions[1], config.prefix)
        try:
            client.call("detector", "detect", Binary(jpeg), timeout=30)
            times = []
            for _ in range(runs):
                t = time.perf_counter()
                client.call("detector", "detect", Binary(jpeg), timeout=30)
                times.append((time.perf_counter() - t) * 1e3)
        finally:
            service.close()
            for s in sessions + [router]:
                s.close()
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", default=str(SHIPPED_DECKS_MODEL), help="for the mAP on scenes")
    parser.add_argument("--rack-model", default=str(SHIPPED_DECKS_RACK_MODEL), help="for reading the rack")
    parser.add_argument("--decks-dir", default=str(ROOT.parent / "shared" / "decks"))
    parser.add_argument("--scenes", type=int, default=100, help="fresh scenes per deck")
    parser.add_argument("--photos", type=int, default=1000, help="twin rack photos, shared among the held-out decks")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--table-photos", type=int, default=200, help="twin photos of the default table")
    parser.add_argument("--corners", default="", help="the corner classifier (default: the shipped one)")
    parser.add_argument("--time-also", default="", metavar="ONNX", help="time a read checked by this classifier too")
    parser.add_argument("--read-also", default="", metavar="ONNX",
                        help="read the held-out decks' photos checked by this classifier too, seconded as the "
                             "default is (the same photos)")
    parser.add_argument("--boxes", default=str(SHIPPED_BOXES),
                        help="the second stage: reading each box again for the mAP, and seconding the corner check "
                             "in the rack reads ('' for the detector alone)")
    parser.add_argument("--skip-map", action="store_true", help="only the rack reads and the times")
    parser.add_argument("--skip-times", action="store_true", help="leave the runtime and service timings out")
    args = parser.parse_args()
    decks_dir = Path(args.decks_dir)
    model, rack_model = Model(args.model), Model(args.rack_model)
    second_stage = BoxClassifier(args.boxes) if args.boxes else None

    if not args.skip_times:
        photos = sample_photos([deck_spec(d, decks_dir) for d in HELD_OUT_DECKS])
        t = read_times(rack_model.path, photos, other=args.time_also)
        settings = CellConfig().detector
        print(f"rack read of a photo of each held-out deck (input {rack_model.input_hw[1]}x{rack_model.input_hw[0]}; "
              f"strips, letterbox, forward, NMS, "
              f"filters, slots, crops, classifier), ms p50 with the corner check by runtime of the detector / "
              f"the classifier: " + ", ".join(f"{rd} / {rc} {ms:.1f}" for (rd, rc), ms in t["checked"].items())
              + f"; configured ({settings.runtime} / {settings.corner_runtime}) "
              f"{t['checked'][(settings.runtime, settings.corner_runtime)]:.1f}")
        print("  without the check: " + ", ".join(f"{r} {ms:.1f}" for r, ms in t["alone"].items())
              + "; the detector's bare forward: " + ", ".join(f"{r} {ms:.1f}" for r, ms in t["bare"].items())
              + "; the classifier (every net) on 13 crops: " + ", ".join(f"{r} {ms:.1f}" for r, ms in t["corners"].items())
              + "; the pips' witness on 13 crops: " + ", ".join(f"{r} {ms:.1f}" for r, ms in t["pips"].items())
              + (f"; checked by {Path(args.time_also).name} instead {t['other']['']:.1f}" if args.time_also else ""))
        print(f"the service's detect verb through Zenoh (decode, read, annotate, encode, write, publish): "
              f"{service_ms(photos[0]):.1f} ms p50 with {settings.runtime} / {settings.corner_runtime}")

    if not args.skip_map:
        readers = {"detector alone": model}
        if second_stage:
            readers[f"with its second stage ({second_stage.path.stem})"] = TwoStage(model, second_stage)
        for title, names in ((f"held-out decks ({args.scenes} scenes each)", HELD_OUT_DECKS),
                             ("trained decks", TRAINED_DECKS), ("drawn styles (trained)", TRAINED_STYLES),
                             ("drawn style never trained on", HELD_OUT_STYLES)):
            for reader, maps in map_per_deck(readers, names, decks_dir, args.scenes).items():
                print_table(f"{title}, {reader}", maps)

    if args.table_photos:
        default_table(args.table_photos, args.seed)
    if args.photos:
        rack_reads(rack_model, args.photos, args.seed, decks_dir, args.corners, args.read_also, args.boxes)
    meta = model.meta
    if "train_wall_s" in meta:
        total = float(meta.get("train_wall_s_total", meta["train_wall_s"]))
        print(f"training wall time of this model: {total / 60:.1f} min in all, its last run "
              f"{float(meta['train_wall_s']) / 60:.1f} min ({meta.get('command', '')})")
    if second_stage:
        print(f"training wall time of its second stage ({second_stage.path.name}): "
              f"{float(read_metadata(second_stage.path)[0].get('train_wall_s', 'nan')) / 60:.1f} min")


def default_table(photos: int, seed: int) -> None:
    """The README's main command's reads: the default config's deck and reader on the twin as it
    renders in a round (no added light), the detector alone and with the corner check."""
    config = CellConfig()
    alone = replace(config, detector=replace(config.detector, corners="off"))
    readers = {"detector alone": RackReader(alone), "with the corner check": RackReader(config)}
    rates = rack_read_rates(readers, photos, seed, config=config, light=False)
    for reader, r in rates.items():
        print(f"default table ({config.sim.deck}, {readers[reader].model.path.name}), {photos} twin "
              f"photos, {reader}: first photo {r['first_photo_rate']:.1%}, within 3 {r['within_3_rate']:.1%}, "
              f"wrong accepted {r['wrong_accepted']}")


def rack_reads(rack_model: Model, photos: int, seed: int, decks_dir: Path, corners: str = "", also: str = "",
               boxes: str = "") -> None:
    """The held-out decks' rack reads by the detector alone, with the corner check, with the corner
    check seconded by the box classifier ``boxes``, with the pips' witness of the suits as well
    (the default read) and, where given, with another classifier's check seconded and witnessed
    alike; the same photos."""
    config = CellConfig()

    def checked(classifier: str, second_stage: str = "off", pips: str = "off") -> RackReader:
        return RackReader(replace(config, detector=replace(config.detector, corners=classifier, boxes=second_stage,
                                                           pips=pips)), rack_model)

    readers = {"detector alone": checked("off"), "with the corner check": checked(corners)}
    if boxes:
        readers[f"with the corner check seconded by the second stage ({Path(boxes).stem})"] = checked(corners, boxes)
    readers[f"{'seconded and ' if boxes else ''}witnessed by the pips ({SHIPPED_PIPS.stem}; the default)"] = \
        checked(corners, boxes or "off", config.detector.pips)
    if also:
        readers[f"checked by {also}" + (" and seconded" if boxes else "") + " and witnessed"] = \
            checked(also, boxes or "off", config.detector.pips)
    per_deck = max(1, photos // len(HELD_OUT_DECKS))
    totals = {name: np.zeros(3) for name in readers}
    refusals = {name: Counter() for name in readers}
    for k, name in enumerate(HELD_OUT_DECKS):
        rates = rack_read_rates(readers, per_deck, seed + k, deck=deck_spec(name, decks_dir))
        for reader, r in rates.items():
            print(f"  twin rack photos of {name} ({per_deck}, random light), {reader}: first photo "
                  f"{r['first_photo_rate']:.1%}, within 3 {r['within_3_rate']:.1%}, wrong accepted {r['wrong_accepted']}"
                  + (f"; e.g. {r['failures'][0]}" if r["failures"] else "")
                  + refusal_line(r["first_refusals"]) + wrong_read_lines(r))
            refusals[reader].update(r["first_refusals"])
            totals[reader] += [r["first_photo_rate"] * per_deck, r["within_3_rate"] * per_deck, r["wrong_accepted"]]
    n = per_deck * len(HELD_OUT_DECKS)
    for reader, (first, within, wrong) in totals.items():
        print(f"twin rack photos of the held-out decks ({n}), {reader}: 13 cards right from the first photo "
              f"{first / n:.1%}, within 3 photos {within / n:.1%}, wrong reads accepted {int(wrong)}"
              + refusal_line(refusals[reader]))


if __name__ == "__main__":
    main()
