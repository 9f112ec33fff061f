"""Teaching the robot a deck it has never seen, per held-out deck: enrol it from 52 twin-rendered
phone photos (one card a photo, random light and pose), fine-tune the shipped real-deck detector,
the corner classifier and the box classifier on it within a wall-time budget, then print mAP@0.5
(alone and with the second stage) and the corner classifier's accuracy before and after on fresh
data of that deck and of the known decks, the enrolment's accuracy (face corners, index boxes),
and the rack reads of that deck before and after the swap (the same photos; after, also with the
enrolled faces as a third reader, as ``poker-robot enrol`` loads them). The mAP is also measured on more fresh scenes than the
fine-tune's own figures (80 a set, which vary by 0.01-0.02 from one set to the next): of the deck's
own faces, and of each base deck. The fine-tune replays the decks the shipped model was trained on
(from --decks-dir; --shipped-replay: only those a user's machine has, the shipped decks and the drawn
styles).

    python bench/bench_enrol.py [--decks bellot nicu ...] [--minutes 20] [--photos 1000] [--shipped-replay]
    python bench/bench_enrol.py --decks nicu --reread runs/s21   # the rack reads again, a kept run's models
    python bench/bench_enrol.py --decks nicu --reread runs/s21 --highlights   # ... first photos glare over an index or two
    python bench/bench_enrol.py --decks nicu --remap runs/s21 --scene-seed 1   # its mAP again, on other scenes
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.core.config import CellConfig
from services.core.decks import FACE_PX, resolve_deck
from services.detector.boxes import SHIPPED_BOXES, BoxClassifier, TwoStage
from services.detector.enrol import enrol_photos, face_corner_errors, index_box_errors
from services.detector.evaluation import rack_read_rates
from services.detector.finetune import finetune_on_deck, report_lines
from services.detector.inference import SHIPPED_DECKS_MODEL, SHIPPED_DECKS_RACK_MODEL, Model
from services.detector.service import RackReader
from sim.photos import write_card_photos

from bench_detector import SCENE_SEED, TRAINED_DECKS, TRAINED_STYLES, deck_spec, map_per_deck, refusal_line, wrong_read_lines

ROOT = Path(__file__).resolve().parent.parent
HELD_OUT_DECKS = ("bellot", "nicu", "penguins", "spider", "warwick")


def enrolment_errors(photos: Path, truth: dict, deck_dir: Path, measured: Path) -> str:
    """The face corners' errors (photo px) and the index boxes' (the enrolled faces' px, and the
    measured deck's own px: index.json's boxes are tight to its pixel grid with a margin of 1 or 2 of
    its pixels, so at 4 px/mm one pixel of a 70 px deck is 3.6)."""
    corners = np.array(list(face_corner_errors(photos, truth).values()))
    boxes = np.array(list(index_box_errors(deck_dir, measured).values()))
    own = boxes * json.loads((measured / "index.json").read_text())["size"][0] / FACE_PX[0]
    return (f"face corners within {corners.max():.2f} px (worst; median {np.median(corners):.2f}), index boxes "
            f"{np.median(boxes):.1f} px from index.json (median edge; {np.mean(boxes <= 2):.0%} within 2 px, in the "
            f"deck's own pixels {np.mean(own <= 2):.0%})")


def print_maps(name: str, report: dict, decks_dir: Path, scenes: int, base_scenes: int, seed: int = SCENE_SEED) -> None:
    """mAP@0.5 before and after, alone and with the second stage, on fresh scenes (``seed``) of the
    deck's own faces (labelled with its index.json, not the enrolled boxes) and of each base deck."""
    before, after = Model(SHIPPED_DECKS_MODEL), Model(report["onnx"])
    readers = {"before": before, "after": after, "before, with the second stage": TwoStage(before, BoxClassifier(SHIPPED_BOXES)),
               "after, with the second stage": TwoStage(after, BoxClassifier(report["boxes_onnx"]))}
    deck = map_per_deck(readers, [name], decks_dir, scenes, seed)
    print(f"  mAP@0.5 on {scenes} fresh scenes of {name}'s own faces: alone {deck['before'][name]:.4f} -> "
          f"{deck['after'][name]:.4f}, with the second stage {deck['before, with the second stage'][name]:.4f} -> "
          f"{deck['after, with the second stage'][name]:.4f}")
    base = map_per_deck(readers, TRAINED_DECKS + TRAINED_STYLES, decks_dir, base_scenes, seed)
    for stage in ("", ", with the second stage"):
        loss = {d: base[f"before{stage}"][d] - base[f"after{stage}"][d] for d in base["before"]}
        worst = max(loss, key=loss.get)
        print(f"  base decks ({base_scenes} fresh scenes each){stage or ', alone'}: mean mAP@0.5 "
              f"{np.mean(list(base[f'before{stage}'].values())):.4f} -> {np.mean(list(base[f'after{stage}'].values())):.4f}; "
              f"the most lost {worst} {base[f'before{stage}'][worst]:.4f} -> {base[f'after{stage}'][worst]:.4f} "
              f"({-loss[worst]:+.4f})", flush=True)


def print_rack_reads(name: str, source: Path, report: dict, deck_dir: Path, photos: int, seed: int,
                     highlights: bool = False) -> None:
    """The deck's rack reads before and after the swap to a fine-tune's models (``report``), the same
    photos; with ``highlights``, a lamp's highlight over one or two indices of each first photo."""
    config = CellConfig()
    swapped = replace(config, detector=replace(config.detector, corners=report["corners_onnx"], boxes=report["boxes_onnx"]))
    readers = {"before, with the corner check": RackReader(config, Model(SHIPPED_DECKS_RACK_MODEL)),
               "after, detector alone": RackReader(replace(config, detector=replace(config.detector, corners="off")),
                                                   Model(report["rack_onnx"])),
               "after, with the corner check": RackReader(swapped, Model(report["rack_onnx"])),
               "after, with the corner check and the enrolled faces (what poker-robot enrol loads)": RackReader(
                   replace(swapped, detector=replace(swapped.detector, deck=str(deck_dir))), Model(report["rack_onnx"]))}
    rates = rack_read_rates(readers, photos, seed, deck=str(source), highlights=highlights)
    kind = ", a highlight over one or two indices of each first photo" if highlights else ""
    for reader, rack in rates.items():
        print(f"  rack photos of {name} ({photos}{kind}), {reader}: first photo {rack['first_photo_rate']:.1%}, "
              f"within 3 {rack['within_3_rate']:.1%}, wrong accepted {rack['wrong_accepted']}"
              + refusal_line(rack["first_refusals"]) + wrong_read_lines(rack), flush=True)


def kept_report(kept: Path, name: str) -> dict:
    """The report of the fine-tune a run kept (``--keep``) in ``kept``/``name``."""
    report_file = kept / name / "ft" / "finetune.json"
    if not report_file.is_file():
        raise SystemExit(f"{report_file}: no kept fine-tune of {name} there (run with --keep {kept} first)")
    print(f"{name}: the kept enrolment and fine-tune in {kept / name}", flush=True)
    return json.loads(report_file.read_text())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--decks", nargs="+", default=list(HELD_OUT_DECKS), help="names of decks in --decks-dir")
    parser.add_argument("--decks-dir", default=str(ROOT.parent / "shared" / "decks"))
    parser.add_argument("--minutes", type=float, default=20.0, help="budget of each fine-tune")
    parser.add_argument("--photos", type=int, default=1000, help="rack photos of each deck after the swap")
    parser.add_argument("--scenes", type=int, default=400,
                        help="fresh scenes of the deck's own faces (its index.json boxes) for the mAP before and after")
    # at 40 a base deck's change is mostly the sample's: penguins' flying-high -0.0179 on 40, +0.0011 on 200 (session 29)
    parser.add_argument("--base-scenes", type=int, default=200, help="fresh scenes of each base deck, the same before and after")
    parser.add_argument("--seed", type=int, default=2027)
    parser.add_argument("--scene-seed", type=int, default=SCENE_SEED, help="of the fresh scenes for the mAP")
    parser.add_argument("--enrol-only", action="store_true", help="measure the enrolment alone, no fine-tune")
    parser.add_argument("--keep", metavar="DIR", help="keep each deck's photos, enrolled deck and models in DIR/DECK")
    parser.add_argument("--shipped-replay", action="store_true",
                        help="replay only the shipped decks and drawn styles (a machine without the trained decks)")
    parser.add_argument("--reread", metavar="DIR", help="no enrolment or fine-tune: the rack reads again with the "
                        "deck and models a run kept in DIR/DECK (--keep), the same photos")
    parser.add_argument("--highlights", action="store_true", help="with --reread: other photos (from --seed + 3100), "
                        "each first photo with a lamp's highlight over the index of one or two slots")
    parser.add_argument("--remap", metavar="DIR", help="no enrolment or fine-tune: the mAP figures again for the models "
                        "a run kept in DIR/DECK (--keep), on --scenes / --base-scenes from --scene-seed")
    args = parser.parse_args()
    for name in args.decks:  # a path would put --keep's files inside the deck's own folder
        if Path(name).name != name:
            parser.error(f"--decks {name}: the name of a deck in --decks-dir, not a path")
    replay = () if args.shipped_replay else tuple(deck_spec(d, Path(args.decks_dir)) for d in TRAINED_DECKS)
    for k, name in enumerate(args.decks):
        source = Path(args.decks_dir) / name
        if args.reread:
            kept = Path(args.reread)
            print_rack_reads(name, source, kept_report(kept, name), kept / name / "deck", args.photos,
                             args.seed + (3100 if args.highlights else 100) + k, args.highlights)
            continue
        if args.remap:
            print_maps(name, kept_report(Path(args.remap), name), Path(args.decks_dir), args.scenes, args.base_scenes,
                       args.scene_seed)
            continue
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(args.keep) / name if args.keep else Path(tmp)
            t = time.time()
            truth = write_card_photos(tmp / "photos", resolve_deck(str(source)), args.seed + k, progress=False)
            deck_dir = enrol_photos(tmp / "photos", tmp / "deck", progress=False)
            errors = enrolment_errors(tmp / "photos", truth, deck_dir, source)
            print(f"{name}: enrolled from 52 twin photos in {time.time() - t:.0f} s; {errors}", flush=True)
            if args.enrol_only:
                continue
            r = finetune_on_deck(str(SHIPPED_DECKS_MODEL), str(deck_dir), args.minutes, str(tmp / "ft"), args.seed + k,
                                 log=lambda *_: None, replay=replay)
            print(f"  fine-tune: {r['wall_s'] / 60:.1f} min in all, {r['steps']} detector steps, {len(r['replayed'])} "
                  f"decks replayed; its own figures:")
            print("\n".join(report_lines(r)))
            print_maps(name, r, Path(args.decks_dir), args.scenes, args.base_scenes, args.scene_seed)
            print_rack_reads(name, source, r, deck_dir, args.photos, args.seed + 100 + k)


if __name__ == "__main__":
    main()
