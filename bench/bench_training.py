"""The training steps of a fine-tune on this CPU, as ``poker-detector train --decks`` runs them:
milliseconds a step of the detector (16 crops of 320 px, from the shipped real-deck model) and of
the box classifier (128 box crops, from the shipped one), the forward in float32 and in bfloat16
(``TrainSettings.precision``, ``CornerSettings.precision``), and the detector's in bfloat16 with the
parts a fine-tune freezes left out of the backward pass (``finetune.FROZEN``). The same seeded steps
in each; the variants take turns, so a shared machine's slow minutes fall on all of them alike.

    python bench/bench_training.py [--steps 40] [--rounds 3]
"""
from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.core.decks import resolve_deck, shipped_deck_names
from services.detector import train as training
from services.detector.boxes import BOX_ZOOM, SHIPPED_BOXES
from services.detector.corners import BOX_VIEW
from services.detector.cornerdata import write_box_crops
from services.detector.cornertrain import CornerSettings, net_width, corner_nets, train_corners
from services.detector.finetune import FROZEN
from services.detector.inference import SHIPPED_DECKS_MODEL
from services.detector.synthetic import write_yolo_dataset


def step_ms(settings) -> float:
    """Wall milliseconds a step of a run of the detector's or a classifier's ``settings`` (its data
    read and augmented included)."""
    run = training.train if isinstance(settings, training.TrainSettings) else train_corners
    history = run(settings, log=lambda *_: None)["history"][-1]
    return 1000 * history["elapsed_s"] / history["steps"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="steps a run")
    parser.add_argument("--rounds", type=int, default=3, help="runs of each variant, taking turns")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        decks = tuple(resolve_deck(n) for n in shipped_deck_names())
        scenes = write_yolo_dataset(Path(tmp) / "scenes", 200, 29, decks, progress=False).parent
        crops = write_box_crops(Path(tmp) / "box-crops", 300, 30, decks, progress=False)
        loops = {
            "detector": training.TrainSettings(train=[str(scenes)], val=None, out=str(Path(tmp) / "run"), epochs=1,
                                               steps_per_epoch=args.steps, lr=1e-3, init=str(SHIPPED_DECKS_MODEL),
                                               freeze_norm=True, onnx=False),
            "box classifier": CornerSettings(train=[str(crops)], val=[], out=str(Path(tmp) / "boxes"), epochs=1,
                                             lr=1e-3, init=str(SHIPPED_BOXES), zoom=BOX_ZOOM,
                                             width=net_width(corner_nets(SHIPPED_BOXES)[BOX_VIEW.name][0]))}
        variants = {(loop, p): replace(settings, precision=p) for loop, settings in loops.items() for p in ("fp32", "bf16")}
        variants["detector", f"bf16, {' and '.join(FROZEN)} frozen"] = replace(loops["detector"], precision="bf16",
                                                                              frozen=FROZEN)
        times = {key: [] for key in variants}
        for k in range(args.rounds):
            for key, runs in times.items():
                runs.append(step_ms(variants[key]))
            print(f"round {k + 1}/{args.rounds}: " + ", ".join(f"{loop} {p} {t[-1]:.0f}" for (loop, p), t in times.items()),
                  flush=True)
    print(f"a fine-tune's training steps (median ms a step, {args.rounds} runs each; the detector {args.steps} steps a "
          f"run) -- 'auto' picks {training.training_precision('auto')} here")
    for loop in loops:
        reference = float(np.median(times[loop, "fp32"]))
        print(f"  {loop:<15} " + "   ".join(f"{p} {np.median(t):5.0f} ms (x{reference / np.median(t):.2f})"
                                           for (name, p), t in times.items() if name == loop))


if __name__ == "__main__":
    main()
