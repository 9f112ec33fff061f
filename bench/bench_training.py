"""The detector's training step on this CPU: milliseconds a step of a fine-tune from the shipped
real-deck model (16 crops of 320 px, as ``poker-detector train --decks`` runs it), the forward in
float32 and in bfloat16 (``TrainSettings.precision``). The same seeded steps in each; the two take
turns, so a shared machine's slow minutes fall on both alike.

    python bench/bench_training.py [--steps 40] [--rounds 3]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.detector import train as training
from services.detector.inference import SHIPPED_DECKS_MODEL
from services.detector.synthetic import write_yolo_dataset
from services.core.decks import resolve_deck, shipped_deck_names


def step_ms(settings: training.TrainSettings) -> float:
    """Wall milliseconds a step of ``settings``' run (its data read and cropped included)."""
    history = training.train(settings, log=lambda *_: None)["history"][-1]
    return 1000 * history["elapsed_s"] / history["steps"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="steps a run")
    parser.add_argument("--rounds", type=int, default=3, help="runs of each variant, taking turns")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "scenes"
        write_yolo_dataset(data, 200, 29, tuple(resolve_deck(n) for n in shipped_deck_names()), progress=False)
        base = training.TrainSettings(train=[str(data)], val=None, out=str(Path(tmp) / "run"), epochs=1,
                                      steps_per_epoch=args.steps, lr=1e-3, init=str(SHIPPED_DECKS_MODEL),
                                      freeze_norm=True, onnx=False)
        times: dict[str, list[float]] = {"fp32": [], "bf16": []}
        for k in range(args.rounds):
            for precision, runs in times.items():
                runs.append(step_ms(replace(base, precision=precision)))
            print(f"round {k + 1}/{args.rounds}: " + ", ".join(f"{n} {t[-1]:.0f}" for n, t in times.items()), flush=True)
    print(f"detector fine-tune step ({args.steps} steps a run, {args.rounds} runs each; median ms a step)"
          f" -- 'auto' picks {training.training_precision('auto')} here")
    reference = float(np.median(times["fp32"]))
    for name, t in times.items():
        print(f"  {name:<6} {np.median(t):6.0f} ms   x{reference / np.median(t):.2f}")


if __name__ == "__main__":
    main()
