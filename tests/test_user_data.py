"""The detector on a user's own YOLO-format dataset: class names mapped by name, clear errors
for bad datasets, and fine-tuning from the shipped model."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from services.core.cards import DETECTOR_CLASSES
from services.core.datasets import HIDDEN_FOLDER
from services.detector.dataset import DatasetError, load_dataset
from services.detector.evaluation import evaluate_dataset
from services.detector.inference import Model
from services.detector.synthetic import write_yolo_dataset
from services.detector.inference import SHIPPED_MODEL

MODEL = SHIPPED_MODEL
SHIPPED_FLOOR = 0.75  # mAP@0.5 of the shipped model on a few drawn-style scenes (it scores ~0.9 on many)


@pytest.fixture(scope="module")
def canonical(tmp_path_factory) -> Path:
    return write_yolo_dataset(tmp_path_factory.mktemp("canonical"), 8, seed=55, progress=False).parent


def shuffled_copy(src: Path, dst: Path, seed: int = 3) -> Path:
    """The same images and boxes, with another class order in data.yaml, the labels and the
    partly hidden indices' labels."""
    order = list(np.random.default_rng(seed).permutation(len(DETECTOR_CLASSES)))  # new index -> old class
    new_of_old = {old: new for new, old in enumerate(order)}
    shutil.copytree(src / "images", dst / "images")
    for folder in ("labels", HIDDEN_FOLDER):
        (dst / folder).mkdir()
        for label in (src / folder).glob("*.txt"):
            lines = [line.split() for line in label.read_text().splitlines() if line.strip()]
            (dst / folder / label.name).write_text("".join(f"{new_of_old[int(f[0])]} {' '.join(f[1:])}\n" for f in lines))
    names = [DETECTOR_CLASSES[old].lower().replace("10", "T") for old in order]  # other spelling too
    (dst / "data.yaml").write_text("train: images\nval: images\nnames: [" + ", ".join(f"'{n}'" for n in names) + "]\n")
    return dst


def test_class_order_in_the_dataset_does_not_change_the_result(canonical, tmp_path):
    shuffled = shuffled_copy(canonical, tmp_path / "shuffled")
    a, b = load_dataset(canonical), load_dataset(shuffled)
    assert [i.classes.tolist() for i in a] == [i.classes.tolist() for i in b]
    assert [i.hidden_classes.tolist() for i in a] == [i.hidden_classes.tolist() for i in b]
    model = Model(MODEL)
    ra = evaluate_dataset(model, a, progress=False)
    rb = evaluate_dataset(model, b, progress=False)
    assert ra["map50"] >= SHIPPED_FLOOR  # the shipped model reads the drawn styles
    assert ra["map50"] == pytest.approx(rb["map50"]) and ra["map50_95"] == pytest.approx(rb["map50_95"])


def test_a_folder_without_data_yaml_uses_the_canonical_order(canonical, tmp_path):
    shutil.copytree(canonical / "images", tmp_path / "plain" / "images")
    shutil.copytree(canonical / "labels", tmp_path / "plain" / "labels")
    (tmp_path / "plain" / "labels" / sorted((canonical / "labels").iterdir())[0].name).unlink()
    items = load_dataset(tmp_path / "plain")
    assert len(items) == 8 and len(items[0].classes) == 0  # a missing label file: an image with no boxes


def test_bad_label_line_names_file_and_line(canonical, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(canonical, bad)
    label = sorted((bad / "labels").iterdir())[2]
    label.write_text(label.read_text() + "7 0.5 0.5 0.1\n")
    with pytest.raises(DatasetError) as err:
        load_dataset(bad)
    assert f"{label}:" in str(err.value) and "expected 'class cx cy w h'" in str(err.value)
    label.write_text("7 0.99 0.5 0.1 0.1\n")
    with pytest.raises(DatasetError, match="lies outside the image"):
        load_dataset(bad)


def test_unknown_class_name_is_named(canonical, tmp_path):
    bad = tmp_path / "names"
    shutil.copytree(canonical, bad)
    text = (bad / "data.yaml").read_text().replace("  5: 2D", "  5: joker")
    (bad / "data.yaml").write_text(text)
    with pytest.raises(DatasetError) as err:
        load_dataset(bad)
    assert "class 5 'joker' is not a card" in str(err.value)


def test_fine_tuning_from_the_shipped_model(canonical, tmp_path):
    from services.detector.train import TrainSettings, train

    result = train(TrainSettings(train=[str(canonical)], val=None, out=str(tmp_path / "ft"), epochs=1,
                                 steps_per_epoch=2, batch=2, threads=1, init=str(MODEL), synthetic=str(canonical),
                                 synthetic_ratio=0.5), log=lambda *_: None)
    model = Model(result["onnx"])
    items = load_dataset(canonical)
    # two tiny steps from the shipped weights: it still reads as the shipped model does (not from scratch)
    tuned, shipped = (evaluate_dataset(m, items, progress=False)["map50"] for m in (model, Model(MODEL)))
    assert tuned >= SHIPPED_FLOOR and tuned == pytest.approx(shipped, abs=0.05)
    # the fine-tuned model's card counts the shipped model's training time and this run's
    shipped_s = float(Model(MODEL).meta["train_wall_s_total"])
    assert float(model.meta["train_wall_s_total"]) == pytest.approx(shipped_s + result["train_wall_s"], abs=1.0)
