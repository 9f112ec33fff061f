"""The detector's figures: mAP on held-out synthetic scenes, the 13-card read rate on seeded twin
rack photos (first photo, within three), inference time per frame on this CPU (preprocessing,
NMS and filters included) beside the raw network, and the shipped model's training wall time.

    python bench/bench_detector.py [--model M] [--holdout 300] [--photos 500] [--seed 2026]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from services.core.config import CellConfig
from services.detector.dataset import load_dataset
from services.detector.evaluation import HOLDOUT_SEED, evaluate_dataset, rack_read_rate
from services.detector.inference import SHIPPED_MODEL, SHIPPED_RACK_MODEL, Model
from services.detector.service import RackReader
from services.detector.synthetic import write_yolo_dataset


def inference_ms(model: Model, runs: int = 60) -> tuple[float, float]:
    """Median ms of reading a 1280x960 rack photo (crop, letterbox, forward, decode, NMS, filters,
    slots; the annotated picture excluded), and of the bare network forward."""
    from sim.photos import rack_photo
    from sim.twin import Twin

    config = CellConfig()
    twin = Twin(config)
    photo = rack_photo(twin, np.random.default_rng(0), ("classic",))[0]
    twin.close()
    reader = RackReader(config, model)
    blob = cv2.dnn.blobFromImage(np.zeros((*model.input_hw, 3), np.uint8), 1 / 255.0, swapRB=True)
    full, bare = [], []
    for _ in range(runs):
        full.append(reader.read(photo)[0]["ms"] / 1e3)  # detection and filters, not the annotation
        t = time.perf_counter()
        model.net.setInput(blob)
        model.net.forward()
        bare.append(time.perf_counter() - t)
    return float(np.median(full)) * 1e3, float(np.median(bare)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", default=str(SHIPPED_MODEL), help="for the mAP on held-out scenes")
    parser.add_argument("--rack-model", default=str(SHIPPED_RACK_MODEL), help="for reading the rack")
    parser.add_argument("--holdout", type=int, default=300)
    parser.add_argument("--photos", type=int, default=500)
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args()
    cv2.setNumThreads(2)
    model, rack_model = Model(args.model), Model(args.rack_model)
    for name, m in (("rack model", rack_model), ("full-frame model", model)):
        full, bare = inference_ms(m)
        print(f"{name}, input {m.input_hw[1]}x{m.input_hw[0]}, on this CPU: {full:.1f} ms per rack photo "
              f"(crop, letterbox, forward, NMS, filters, slots), bare forward {bare:.1f} ms (cv2.dnn)")
    with tempfile.TemporaryDirectory() as tmp:
        write_yolo_dataset(Path(tmp), args.holdout, HOLDOUT_SEED, progress=False)
        m = evaluate_dataset(model, load_dataset(tmp), progress=False)
    print(f"held-out synthetic scenes ({args.holdout}): mAP@0.5 {m['map50']:.4f}, mAP@0.5:0.95 {m['map50_95']:.4f}, "
          f"precision {m['precision']:.3f}, recall {m['recall']:.3f} at confidence 0.1")
    r = rack_read_rate(rack_model, args.photos, args.seed, progress=True)
    print(f"twin rack photos ({r['photos']} seeded deals): 13 cards right from the first photo {r['first_photo_rate']:.1%}, "
          f"within 3 photos {r['within_3_rate']:.1%}, wrong reads accepted {r['wrong_accepted']}")
    meta = model.meta
    if "train_wall_s" in meta:
        total = float(meta.get("train_wall_s_total", meta["train_wall_s"]))
        print(f"training wall time of this model: {total / 60:.1f} min in all, its last run "
              f"{float(meta['train_wall_s']) / 60:.1f} min ({meta.get('command', '')})")


if __name__ == "__main__":
    main()
