"""Fine-tuning a detector on a user's deck within a wall-time budget:
``poker-detector train --from MODEL --decks DECK_DIR --minutes M``.

Scenes and twin rack photos of the new deck are trained on together with scenes of the decks the
model already knows (the shipped decks and the drawn styles), so it learns the new faces without
forgetting the old. The budget covers the whole command: data, training, export and the before /
after figures on fresh held-out scenes of the new deck and of the known decks.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from services.core.cardface import STYLE_NAMES
from services.core.decks import drawn_deck, load_deck_folder, resolve_deck, shipped_deck_names
from services.core.errors import ConfigError
from .dataset import load_dataset
from .evaluation import evaluate_dataset
from .inference import Model
from .synthetic import write_yolo_dataset

RACK_HW = (192, 640)
RESERVE_S = 75.0  # of the budget, kept for the export and the figures after training


@dataclass(frozen=True)
class DeckData:
    scenes: int = 320  # of the new deck, to train on
    twin_photos: int = 40  # of the new deck in the rack
    replay: int = 320  # of the known decks, so nothing is forgotten
    held_out: int = 80  # fresh scenes each of the new deck and of the known decks, for the figures


def known_decks() -> tuple:
    return tuple(resolve_deck(n) for n in shipped_deck_names()) + tuple(drawn_deck(s) for s in STYLE_NAMES)


def _scores(model: Model, sets: dict[str, Path]) -> dict[str, float]:
    return {name: round(evaluate_dataset(model, load_dataset(path), progress=False)["map50"], 4)
            for name, path in sets.items()}


def finetune_on_deck(model: str, deck_dir: str, minutes: float, out: str, seed: int = 0,
                     data: DeckData = DeckData(), reserve_s: float = RESERVE_S, log=print) -> dict:
    """Fine-tune ``model`` on the deck in ``deck_dir``; the new model (full frame and rack input)
    and its figures land in ``out``."""
    from sim.photos import write_twin_dataset
    from .train import TrainSettings, export_checkpoint, train

    started = time.time()
    deck = load_deck_folder(deck_dir)
    needed_s = reserve_s + 10 + 60 * (data == DeckData())  # the default data takes a minute to write
    if minutes * 60 <= needed_s:
        raise ConfigError(f"--minutes {minutes:g}: too short a budget (data, export and figures take "
                          f"{needed_s / 60:.1f} minutes of it)")
    work = Path(out) / "data"
    known = known_decks()
    log(f"fine-tuning {model} on deck {deck.name} within {minutes:g} min: writing scenes")
    write_yolo_dataset(work / "deck", data.scenes, seed, (deck,), progress=False)
    write_yolo_dataset(work / "replay", data.replay, seed + 1, known, progress=False)
    write_twin_dataset(work / "twin", data.twin_photos, seed + 2, (deck,), progress=False)
    held_out = {deck.name: work / "held-out-deck", "known decks": work / "held-out-known"}
    write_yolo_dataset(held_out[deck.name], data.held_out, seed + 3, (deck,), progress=False)
    write_yolo_dataset(held_out["known decks"], data.held_out, seed + 4, known, progress=False)
    before = _scores(Model(model), held_out)
    log(f"before: {json.dumps(before)}")
    left_min = (minutes * 60 - (time.time() - started) - reserve_s) / 60
    settings = TrainSettings(train=[str(work / "deck"), str(work / "replay")], val=None, out=str(out),
                             epochs=1, steps_per_epoch=1_000_000, lr=1e-3, seed=seed, init=model,
                             synthetic=str(work / "twin"), synthetic_ratio=0.25, minutes=left_min,
                             model_name="cards-detector", extra={"finetuned_on": deck.name})
    result = train(settings, log=lambda *_: None)
    rack = export_checkpoint(Path(out) / "last.pt", Path(out) / "cards-detector-rack.onnx", RACK_HW)
    after = _scores(Model(result["onnx"]), held_out)
    report = {"onnx": result["onnx"], "rack_onnx": str(rack), "deck": deck.name, "before": before, "after": after,
              "steps": result["history"][-1]["steps"], "train_wall_s": result["train_wall_s"],
              "wall_s": round(time.time() - started, 1)}
    (Path(out) / "finetune.json").write_text(json.dumps(report, indent=1))
    return report
