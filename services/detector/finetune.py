"""Fine-tuning a detector on a user's deck within a wall-time budget:
``poker-detector train --from MODEL --decks DECK_DIR --minutes M``.

Scenes and twin rack photos of the new deck are trained on together with scenes of the decks the
model already knows and may ship (the shipped decks and the drawn styles), and of any other decks
given to replay (``--replay``: the decks the model was trained on, where this machine has them), so
it learns the new faces without forgetting those (a deck it was trained on and does not replay is
partly forgotten: MODEL_CARD.md). So are the corner classifier (on rack crops and faces) and the
detector's second stage, the box classifier (on the scenes' index boxes), unless it already reads
the new deck's crops (KNOWN_ACCURACY, BOX_KNOWN_ACCURACY). The detector's first layers are not
trained (FROZEN), and the fine-tuned box classifier's weights are taken half-way back to the base's
(BOX_BLEND, WiSE-FT): both keep the base decks while the rest learns the new one. The budget covers the whole
command: data, training, export and the before / after figures on fresh held-out scenes of the new
deck and of the known decks.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from services.core.cardface import STYLE_NAMES
from services.core.decks import DeckError, drawn_deck, load_deck_folder, resolve_deck, shipped_deck_names
from services.core.errors import ConfigError
from .boxes import BOX_ZOOM, SHIPPED_BOXES, BoxClassifier, TwoStage
from .corners import BOX_VIEW, SHIPPED_ENSEMBLE
from .cornertrain import CornerSettings, combine_corners, corner_nets, net_width, train_corners
from .dataset import load_dataset
from .evaluation import evaluate_dataset
from .inference import Model
from .synthetic import write_yolo_dataset

RACK_HW = (192, 640)
RESERVE_S = 90.0  # of the budget, kept for the export and the figures after training


@dataclass(frozen=True)
class DeckData:
    # Scenes are cheap (about 25 a second) and read from disk as needed; a fine-tune of 2,500 steps
    # on 320 of each overfits them and forgets (a replayed style lost 0.10 mAP), so there are many
    scenes: int = 1600  # of the new deck, to train on
    twin_photos: int = 40  # of the new deck in the rack (their corner crops train the corner classifier too)
    replay: int = 1600  # of the known decks, so nothing is forgotten
    held_out: int = 80  # fresh scenes each of the new deck and of the known decks, for the figures
    face_crops: int = 2600  # corner crops straight from the new deck's faces
    replay_crops: int = 2600  # of the known decks' faces
    held_out_photos: int = 20  # fresh twin rack photos each of the new deck and the known decks: corner accuracy
    box_scenes: int = 600  # of the new deck and as many of the known decks: their index boxes train the box classifier


CORNER_SHARE = 0.3  # of the training time, for the corner classifier
BOX_SHARE = 0.1  # ... and for the box classifier (the detector's second stage)
# A classifier that already reads this share of the new deck's crops right, before any training on
# them, is kept as it is and its time goes to the detector. Fine-tuning the corner classifier cost the
# detector 1,100 of its 2,800 steps (nicu's mAP 0.983 -> 0.979, session 18), and where it read the deck's
# crops 0.989-0.992 (the five nets on nicu) it read no better after the swap: on 1,200 nicu deals,
# fine-tuned / kept, 96.5 / 96.6 % from the first photo, 4 / 2 wrong reads. Where it read 0.939 (session
# 9's on bellot), fine-tuning it and the detector took the rack reads from 81 to 92 % (MODEL_CARD.md, session 21)
KNOWN_ACCURACY = 0.98
# ... the box classifier at this share: fine-tuned on nicu it lost up to 0.016 mAP on a base deck (knoll,
# with the second stage), kept at 0.989 it read nicu's scenes with the tuned detector 0.987 (MODEL_CARD.md)
BOX_KNOWN_ACCURACY = 0.98
# the detector's parts left as the base model has them (train.FROZEN_PARTS): no backward pass through
# them, so about 1.3 times the steps in the budget (a step 112 ms against 142 ms: bench/bench_training.py, session 31)
FROZEN = ("stem", "p3")
# the share of its own change the fine-tuned detector keeps, its weights averaged with the base's
# (WiSE-FT). Trained whole, it forgot: nicu at 1.0 / 0.7 / 0.5, 400 of its scenes 0.987 / 0.984 / 0.981
# and the base decks' most lost -0.017 / -0.022 / -0.008 (40 scenes each; MODEL_CARD.md), so it kept 0.5.
# With FROZEN left as they were it forgets less: bellot (5,858 steps) at 1.0 / 0.5, 400 of its scenes
# 0.9812 / 0.9728 and the base decks' most lost -0.0055 / -0.0048 (200 scenes each; session 31)
DETECTOR_BLEND = 1.0
# ... and the box classifier's: bellot's at 1.0 / 0.7 / 0.5, 400 of its scenes 0.9728 / 0.9709 / 0.9683 with the
# tuned detector and the base decks' worst of five -0.0175 / -0.0093 / -0.0064 (serif; 200 scenes each; session 29);
# with session 31's unblended frozen detector at 1.0 / 0.5, 0.9833 / 0.9812 and serif -0.0154 / -0.0055
BOX_BLEND = 0.5
TRAINING_CROPS = ("faces", "rack", "replay")


def known_decks(replay: tuple[str, ...] = ()) -> tuple:
    """The decks a fine-tune replays: the shipped decks, the drawn styles and the decks ``replay``
    names (folders or names; a bad one raises DeckError), each once. Decks are told apart by name
    in the fine-tune's data, so two folders of one name are refused."""
    decks = [resolve_deck(n) for n in shipped_deck_names()] + [drawn_deck(s) for s in STYLE_NAMES]
    decks += [resolve_deck(str(spec)) for spec in replay]
    known: dict[str, object] = {}
    for deck in decks:
        first = known.setdefault(deck.name, deck)
        if Path(first.source).resolve() != Path(deck.source).resolve():
            raise DeckError(f"two decks named {deck.name!r} to replay: {first.source} and {deck.source} "
                            "(rename one folder)")
    return tuple(known.values())


def _scores(model: Model, sets: dict[str, Path]) -> dict[str, float]:
    return {name: round(evaluate_dataset(model, load_dataset(path), progress=False)["map50"], 4)
            for name, path in sets.items()}


def _corner_data(work: Path, deck, known: tuple, data: DeckData, seed: int, views) -> dict[str, dict[str, Path]]:
    """By view name, crops of each of the classifier's ``views``: to train on (the new deck's faces
    and rack photos), to replay (the known decks' faces), and fresh held-out rack photos of each
    for the figures (the rack crops of all views cut from the same photos)."""
    from .cornerdata import write_corner_crops, write_face_crops

    def folder(view, name: str) -> Path:
        return work / f"{view.name}-crops" / name

    def rack(name: str, photos: int, seed: int, decks: tuple) -> dict:
        return write_corner_crops({v: folder(v, name) for v in views}, photos, seed, decks, progress=False)

    def faces(view, name: str, count: int, seed: int, decks: tuple) -> Path:
        return write_face_crops(folder(view, name), count, seed, decks, progress=False, view=view)

    racks = {"rack": rack("corners-deck-rack", data.twin_photos, seed + 6, (deck,)),
             deck.name: rack("corners-held-out-deck", data.held_out_photos, seed + 8, (deck,)),
             "known decks": rack("corners-held-out-known", data.held_out_photos, seed + 9, known)}
    return {v.name: {"faces": faces(v, "corners-deck-faces", data.face_crops, seed + 5, (deck,)),
                     "replay": faces(v, "corners-replay", data.replay_crops, seed + 7, known),
                     **{name: folders[v] for name, folders in racks.items()}} for v in views}


def _box_data(work: Path, deck, known: tuple, data: DeckData, seed: int) -> list[str]:
    """Box crops of scenes of the new deck and of the known decks, to train the box classifier on."""
    from .cornerdata import write_box_crops

    return [str(write_box_crops(work / "box-crops" / name, data.box_scenes, seed + k, decks, progress=False))
            for k, (name, decks) in enumerate((("deck", (deck,)), ("replay", known)), start=12)]


def _corner_scores(classifier: str | Path, crops: dict[str, dict[str, Path]]) -> dict[str, float]:
    """The corner classifier's accuracy on the held-out crops (of each of its views) of the new
    deck and of the known decks."""
    from .cornerdata import load_corner_crops
    from .corners import CornerClassifier

    net = CornerClassifier(classifier)
    scores = {}
    for name in [k for k in next(iter(crops.values())) if k not in TRAINING_CROPS]:
        views = [load_corner_crops([crops[v.name][name]]) for v in net.views]
        probs = net.probabilities([images for images, _, _ in views])
        scores[name] = round(float((probs.argmax(1) == views[0][1]).mean()), 4)
    return scores


def _box_accuracy(classifier: BoxClassifier, crops: str | Path) -> float:
    """The box classifier's accuracy on a folder of box crops."""
    from .cornerdata import load_corner_crops

    images, labels, _ = load_corner_crops([crops])
    return round(float((classifier.classifier.probabilities(images).argmax(1) == labels).mean()), 4)


def _finetune_nets(classifier: str | Path, crops: dict[str, list[str]], out: Path, minutes: float, seed: int,
                   deck_name: str, zoom: float = CornerSettings.zoom, alone: float | None = None,
                   suit: float | None = None, blend: float = 1.0) -> tuple[Path, float]:
    """Each net of ``classifier`` fine-tuned on the crop folders of its view (``crops``, by view
    name), the budget shared among them, keeping ``blend`` of its change (its weights averaged with
    its base's), then combined again (keeping the ensemble's bars ``alone`` and ``suit``); returns
    the new classifier and the training's wall seconds."""
    from .cornertrain import _net, export_corners

    base = corner_nets(classifier)
    members = [(name, k, net_width(weights)) for name, nets in base.items() for k, weights in enumerate(nets)]
    runs = [train_corners(CornerSettings(train=crops[name], val=[], out=str(out / f"{name}-{k}"), epochs=1000, lr=1e-3,
                                         seed=seed, width=width, init=classifier, member=k, minutes=minutes / len(members),
                                         zoom=zoom, extra={"finetuned_on": deck_name}), log=lambda *_: None)
            for name, k, width in members]
    if blend < 1:
        for (name, k, _), run in zip(members, runs):
            tuned = corner_nets(run["onnx"])[name][0]
            export_corners({name: [_net(_toward(base[name][k], tuned, blend))]}, Path(run["onnx"]),
                           {"finetuned_on": deck_name, "blend": blend})
    onnx = combine_corners([r["onnx"] for r in runs], out / "cards-corners.onnx", alone, suit) if len(runs) > 1 \
        else Path(runs[0]["onnx"])
    return onnx, sum(r["train_wall_s"] for r in runs)


def _toward(base: dict, tuned: dict, share: float) -> dict:
    """The weights ``tuned`` moved back toward ``base``, keeping ``share`` of their change (WiSE-FT)."""
    import torch

    return {k: torch.lerp(base[k].float(), v.float(), share).to(v.dtype) if v.is_floating_point() else v
            for k, v in tuned.items()}


def _blend_with_base(checkpoint: Path, base_model: str, share: float) -> Path:
    """The fine-tuned weights in ``checkpoint`` moved back toward ``base_model``'s, keeping ``share``
    of their change (in place; returns ``checkpoint``, as it is where ``share`` is 1)."""
    import torch

    from .train import _read_init

    if share == 1:
        return checkpoint
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    base, _ = _read_init(base_model)
    state["ema"] = _toward(base, state["ema"], share)
    torch.save(state, checkpoint)
    return checkpoint


def finetune_on_deck(model: str, deck_dir: str, minutes: float, out: str, seed: int = 0,
                     data: DeckData = DeckData(), reserve_s: float = RESERVE_S, log=print,
                     corners: str | Path = SHIPPED_ENSEMBLE, boxes: str | Path = SHIPPED_BOXES,
                     known_accuracy: float | None = KNOWN_ACCURACY, box_known_accuracy: float | None = BOX_KNOWN_ACCURACY,
                     detector_blend: float = DETECTOR_BLEND, box_blend: float = BOX_BLEND,
                     replay: tuple[str, ...] = ()) -> dict:
    """Fine-tune ``model``, the corner classifier ``corners`` and the box classifier ``boxes`` on
    the deck in ``deck_dir`` (a classifier already reading the deck's crops ``known_accuracy`` right,
    the box classifier ``box_known_accuracy``, is kept as it is; None: fine-tuned), keeping
    ``detector_blend`` of the detector's change and ``box_blend`` of the box classifier's (1: all of
    it), replaying the known decks and those
    ``replay`` names (known_decks); the new models (detector at full frame and
    rack input, corner classifier, box classifier) and their figures (the detector's mAP alone and
    with its second stage) land in ``out``."""
    from sim.photos import write_twin_dataset
    from .corners import CornerClassifier
    from .train import TrainSettings, export_checkpoint, train

    started = time.time()
    deck = load_deck_folder(deck_dir)
    known = tuple(d for d in known_decks(tuple(replay)) if d.name != deck.name)
    needed_s = reserve_s + 10 + 240 * (data == DeckData())  # the default data takes four minutes to write
    for what, share in (("detector", detector_blend), ("box classifier", box_blend)):
        if not 0 <= share <= 1:
            raise ConfigError(f"{what} blend {share:g}: the share of the fine-tune's change to keep is between 0 and 1")
    if minutes * 60 <= needed_s:
        raise ConfigError(f"--minutes {minutes:g}: too short a budget (data, export and figures take "
                          f"{needed_s / 60:.1f} minutes of it)")
    work = Path(out) / "data"
    log(f"fine-tuning {model} on deck {deck.name} within {minutes:g} min, replaying {len(known)} decks: writing scenes")
    write_yolo_dataset(work / "deck", data.scenes, seed, (deck,), progress=False)
    write_yolo_dataset(work / "replay", data.replay, seed + 1, known, progress=False)
    write_twin_dataset(work / "twin", data.twin_photos, seed + 2, (deck,), progress=False)
    held_out = {deck.name: work / "held-out-deck", "known decks": work / "held-out-known"}
    write_yolo_dataset(held_out[deck.name], data.held_out, seed + 3, (deck,), progress=False)
    write_yolo_dataset(held_out["known decks"], data.held_out, seed + 4, known, progress=False)
    base_corners = CornerClassifier(corners)
    views = base_corners.views
    crops = _corner_data(work, deck, known, data, seed, views)
    box_crops = _box_data(work, deck, known, data, seed)
    base = Model(model)
    before = _scores(base, held_out)
    base_boxes = BoxClassifier(boxes)
    two_stage_before = _scores(TwoStage(base, base_boxes), held_out)
    corners_before = _corner_scores(corners, crops)
    boxes_before = _box_accuracy(base_boxes, box_crops[0])  # crops it never trained on
    kept = [name for name, accuracy, bar in (("corner classifier", corners_before[deck.name], known_accuracy),
                                             ("box classifier", boxes_before, box_known_accuracy))
            if bar is not None and accuracy >= bar]
    log(f"before: {json.dumps(before)}, with the second stage {json.dumps(two_stage_before)}, "
        f"corner accuracy {json.dumps(corners_before)}, box accuracy {boxes_before}; kept as they are: {kept or 'none'}")
    left_min = (minutes * 60 - (time.time() - started) - reserve_s) / 60
    keep_corners, keep_boxes = "corner classifier" in kept, "box classifier" in kept
    corner_min = 0.0 if keep_corners else CORNER_SHARE * left_min
    box_min = 0.0 if keep_boxes else BOX_SHARE * left_min
    left_min -= corner_min + box_min
    settings = TrainSettings(train=[str(work / "deck"), str(work / "replay")], val=None, out=str(out),
                             epochs=1, steps_per_epoch=1_000_000, lr=1e-3, seed=seed, init=model,
                             synthetic=str(work / "twin"), synthetic_ratio=0.25, minutes=left_min,
                             model_name="cards-detector", freeze_norm=True, frozen=FROZEN, onnx=False)
    result = train(settings, log=lambda *_: None)
    tuned_pt = _blend_with_base(Path(result["pt"]), model, detector_blend)
    meta = {"finetuned_on": deck.name, "blend": detector_blend, "frozen": ",".join(FROZEN)}
    onnx = export_checkpoint(tuned_pt, Path(out) / "cards-detector.onnx", extra=meta)
    rack = export_checkpoint(tuned_pt, Path(out) / "cards-detector-rack.onnx", RACK_HW, extra=meta)
    corners_onnx, corners_s = (base_corners.path, 0.0) if keep_corners else _finetune_nets(
        corners, {name: [str(c[k]) for k in TRAINING_CROPS] for name, c in crops.items()}, Path(out) / "corners",
        corner_min, seed, deck.name, alone=base_corners.alone, suit=base_corners.suit or None)
    boxes_onnx, boxes_s = (base_boxes.path, 0.0) if keep_boxes else _finetune_nets(
        boxes, {BOX_VIEW.name: box_crops}, Path(out) / "boxes", box_min, seed, deck.name, zoom=BOX_ZOOM, blend=box_blend)
    tuned = Model(onnx)
    after = _scores(tuned, held_out)
    two_stage_after = _scores(TwoStage(tuned, BoxClassifier(boxes_onnx)), held_out)
    boxes_choice = {}
    if not keep_boxes:  # the fine-tuned box classifier only where it reads the held-out scenes better
        boxes_choice = {"base": _scores(TwoStage(tuned, base_boxes), held_out), "fine-tuned": two_stage_after}
        if _base_reads_better(boxes_choice["base"], two_stage_after):
            boxes_onnx, two_stage_after = base_boxes.path, boxes_choice["base"]
    report = {"onnx": str(onnx), "rack_onnx": str(rack), "blend": {"detector": detector_blend, "box classifier": box_blend},
              "frozen": list(FROZEN), "corners_onnx": str(corners_onnx),
              "boxes_onnx": str(boxes_onnx), "deck": deck.name,
              "before": before, "after": after, "two_stage_before": two_stage_before,
              "two_stage_after": two_stage_after, "boxes_choice": boxes_choice,
              "corners_before": corners_before, "corners_after": _corner_scores(corners_onnx, crops),
              "boxes_before": boxes_before, "kept": kept, "replayed": [d.name for d in known],
              "steps": result["history"][-1]["steps"], "train_wall_s": result["train_wall_s"] + corners_s + boxes_s,
              "wall_s": round(time.time() - started, 1)}
    (Path(out) / "finetune.json").write_text(json.dumps(report, indent=1))
    return report


def _base_reads_better(base: dict[str, float], tuned: dict[str, float]) -> bool:
    """Whether the second stage with the base box classifier reads the held-out scenes of the deck
    and of the known decks (``base``, their mAP) at least as well, summed, as with the fine-tuned
    one (``tuned``). Fine-tuned on a deck it read 0.93, a box classifier gained 0.002 mAP there and
    cost a known deck 0.014, where the base one cost it 0.007 (warwick, 400 and 40 fresh scenes each:
    MODEL_CARD.md, session 27)."""
    return sum(base.values()) >= sum(tuned.values())


def report_lines(report: dict) -> list[str]:
    """The before -> after figures of a fine-tune's ``report``, a line per held-out set, and the
    classifiers kept as they were."""
    lines = [f"  {name}: mAP@0.5 {report['before'][name]:.4f} -> {report['after'][name]:.4f}, with the second stage "
             f"{report['two_stage_before'][name]:.4f} -> {report['two_stage_after'][name]:.4f}; corner classifier's "
             f"accuracy {report['corners_before'][name]:.4f} -> {report['corners_after'][name]:.4f}"
             for name in report["before"]]
    if report["kept"]:
        lines.append(f"  kept as they were, already reading the deck's crops right (the corner classifier at least "
                     f"{KNOWN_ACCURACY:g}, the box classifier {BOX_KNOWN_ACCURACY:g}; it read {report['boxes_before']:.4f}): "
                     f"{', '.join(report['kept'])}")
    choice = report["boxes_choice"]
    if choice and _base_reads_better(choice["base"], choice["fine-tuned"]):
        sums = {name: " + ".join(f"{v:.4f}" for v in scores.values()) for name, scores in choice.items()}
        lines.append(f"  the base box classifier kept: with it the second stage read the held-out scenes (the deck + the "
                     f"known decks) {sums['base']}, with the fine-tuned one {sums['fine-tuned']}")
    shares = {what: share for what, share in report["blend"].items() if share < 1 and what not in report["kept"]}
    lines.append(f"  the detector's {' and '.join(report['frozen']) or 'no parts'} left as they were"
                 + "".join(f"; the fine-tuned {what}: {share:g} of its change kept, its weights averaged with the base's"
                           for what, share in shares.items()))
    return lines
