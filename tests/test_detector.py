"""The detector: decoding of the three YOLO ONNX layouts, the paper's filters and acceptance
rule, metrics, datasets, and a short training run that exports a loadable model."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from services.core.cards import DETECTOR_CLASSES
from services.detector.decode import Detections, Layout, detect_layout
from services.detector.filters import in_bands, one_per_class, one_per_corner, read_rack
from services.detector.inference import SHIPPED_MODEL, Model

NC = 52
# two known boxes (x1, y1, x2, y2 in model input pixels) with their classes and scores
BOXES = np.array([[100, 50, 130, 100], [300, 200, 320, 240]], np.float32)
CLASSES = [DETECTOR_CLASSES.index("AS"), DETECTOR_CLASSES.index("10H")]
SCORES = [0.9, 0.6]


class Constant(torch.nn.Module):
    """A 'model' whose head always answers ``out``: enough to test the decoders end to end."""

    def __init__(self, out: np.ndarray):
        super().__init__()
        self.register_buffer("out", torch.from_numpy(out))

    def forward(self, x):
        return self.out + 0 * x.mean()


def export(tmp_path, out: np.ndarray, names=DETECTOR_CLASSES, hw=(480, 640)):
    path = tmp_path / "model.onnx"
    torch.onnx.export(Constant(out.astype(np.float32)), torch.zeros(1, 3, *hw), str(path), dynamo=False, opset_version=17)
    proto = onnx.load(str(path))
    proto.metadata_props.add(key="names", value=str({i: n for i, n in enumerate(names)}))
    onnx.save(proto, str(path))
    return path


def cxcywh(b):
    return [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b[2] - b[0], b[3] - b[1]]


def v8_output(n=100, order=DETECTOR_CLASSES):
    out = np.zeros((1, 4 + NC, n), np.float32)
    out[0, :4, :] = 10
    for k, (box, cls, score) in enumerate(zip(BOXES, CLASSES, SCORES)):
        out[0, :4, k] = cxcywh(box)
        out[0, 4 + order.index(DETECTOR_CLASSES[cls]), k] = score
    return out


def v5_output(n=100):
    out = np.zeros((1, n, 5 + NC), np.float32)
    out[0, :, 2:4] = 10
    for k, (box, cls, score) in enumerate(zip(BOXES, CLASSES, SCORES)):
        out[0, k, :4] = cxcywh(box)
        out[0, k, 4] = 1.0
        out[0, k, 5 + cls] = score
    return out


def e2e_output():
    out = np.zeros((1, 300, 6), np.float32)
    for k, (box, cls, score) in enumerate(zip(BOXES, CLASSES, SCORES)):
        out[0, k] = [*box, score, cls]
    return out


@pytest.mark.parametrize("make,layout", [(v8_output, Layout.YOLOV8), (v5_output, Layout.YOLOV5), (e2e_output, Layout.END_TO_END)])
def test_each_onnx_layout_decodes_to_the_known_boxes(tmp_path, make, layout):
    model = Model(export(tmp_path, make()))
    dets = model.detect(np.zeros((480, 640, 3), np.uint8), confidence=0.1)
    assert model.layout is layout
    assert np.allclose(dets.boxes, BOXES, atol=0.01) and dets.classes.tolist() == CLASSES
    assert np.allclose(dets.scores, SCORES, atol=1e-5)


def test_letterbox_maps_boxes_back_to_the_photo(tmp_path):
    model = Model(export(tmp_path, v8_output()))
    dets = model.detect(np.zeros((960, 1280, 3), np.uint8))  # twice the model input: ratio 0.5
    assert np.allclose(dets.boxes, BOXES * 2, atol=0.05)
    square = Model(export(tmp_path, v8_output(), hw=(640, 640)))
    dets = square.detect(np.zeros((480, 640, 3), np.uint8))  # padded 80 px top and bottom
    assert np.allclose(dets.boxes, BOXES - [0, 80, 0, 80], atol=0.05)


def test_class_names_from_metadata_map_by_name(tmp_path):
    shuffled = list(np.random.default_rng(0).permutation(DETECTOR_CLASSES))
    shuffled = [n.lower().replace("10", "T") for n in shuffled]  # other case, T for ten
    model = Model(export(tmp_path, v8_output(order=[n.upper().replace("T", "10") for n in shuffled]), names=shuffled))
    dets = model.detect(np.zeros((480, 640, 3), np.uint8))
    assert dets.classes.tolist() == CLASSES


def test_layout_detection_refuses_other_shapes():
    assert detect_layout((1, 56, 3549), 52) is Layout.YOLOV8
    assert detect_layout((1, 10647, 57), 52) is Layout.YOLOV5
    assert detect_layout((1, 300, 6), 52) is Layout.END_TO_END
    with pytest.raises(ValueError, match="fits no YOLO layout"):
        detect_layout((1, 10, 10), 52)


def dets(rows):
    """Detections from (x1, y1, x2, y2, score, class name) rows."""
    a = np.array([r[:5] for r in rows], np.float32).reshape(-1, 5)
    return Detections(a[:, :4], a[:, 4], np.array([DETECTOR_CLASSES.index(r[5]) for r in rows], np.int64))


def names(d):
    return [DETECTOR_CLASSES[c] for c in d.classes]


def test_filter_different_classes_on_one_corner_keeps_the_most_confident():
    d = one_per_corner(dets([(10, 10, 30, 50, 0.4, "8S"), (11, 9, 31, 51, 0.7, "6S"), (100, 10, 120, 50, 0.5, "AS")]))
    assert sorted(names(d)) == ["6S", "AS"]


def test_filter_two_boxes_of_one_class_keeps_the_most_confident():
    d = one_per_class(dets([(10, 10, 30, 50, 0.4, "8S"), (300, 300, 320, 340, 0.9, "8S"), (100, 10, 120, 50, 0.5, "AS")]))
    assert sorted(names(d)) == ["8S", "AS"] and 0.9 in d.scores.round(2)


def test_filter_keeps_only_boxes_in_the_rack_bands():
    d = in_bands(dets([(10, 10, 30, 50, 0.4, "8S"), (10, 200, 30, 240, 0.9, "9S"), (10, 500, 30, 540, 0.9, "KD")]),
                 [(0, 60), (480, 560)])
    assert names(d) == ["8S", "KD"]


def rack_of(cards, slot_pixels, extra=()):
    rows = [(u - 10, v - 20, u + 10, v + 20, 0.9, c) for (u, v), c in zip(slot_pixels, cards)]
    return dets(rows + list(extra))


def test_the_13_card_acceptance_rule():
    pixels = np.array([[100 + 80 * i, 500] for i in range(6)] + [[80 + 80 * i, 220] for i in range(7)], float)
    bands = [(450, 550), (170, 270)]
    hand = "AS KS QS JS 10S 9S 8S 7S 6S 5S 4S 3S 2S".split()
    ok = read_rack(rack_of(hand, pixels), bands, pixels)
    assert ok.ok and ok.problem is None and ok.slots.tolist() == list(range(13))
    short = read_rack(rack_of(hand[:12], pixels), bands, pixels)
    assert not short.ok and short.problem == "read 12 cards, expected 13"
    # a second box of a card read twice is dropped, so the count tells what is missing
    twice = read_rack(rack_of(hand[:12] + ["AS"], pixels), bands, pixels)
    assert not twice.ok and "12 cards" in twice.problem
    # the hidden lower index of a card, outside the bands, is ignored
    lower = read_rack(rack_of(hand, pixels, [(500, 700, 520, 740, 0.99, "AD")]), bands, pixels)
    assert lower.ok
    unsure = rack_of(hand, pixels)
    unsure.scores[4] = 0.3
    weak = read_rack(unsure, bands, pixels, accept_confidence=0.5)
    assert not weak.ok and weak.problem == "10S in slot 4 read with confidence 0.30 < 0.50"


def test_row_strips_widen_each_band_and_merge_those_that_overlap():
    from services.detector.service import row_strips

    assert row_strips([(400, 480), (100, 180)], 1000, margin=0.05) == [(50, 230), (350, 530)]
    assert row_strips([(100, 180), (200, 260)], 1000, margin=0.05) == [(50, 310)]
    assert row_strips([(10, 60), (950, 990)], 1000, margin=0.05) == [(0, 110), (900, 1000)]


def test_metrics_perfect_and_wrong_predictions():
    from services.detector.metrics import Evaluator

    ev = Evaluator()
    ev.add(BOXES, [0.9, 0.8], CLASSES, BOXES, CLASSES)
    assert ev.summary()["map50"] == pytest.approx(1.0) and ev.summary()["map50_95"] == pytest.approx(1.0)
    wrong = Evaluator()
    wrong.add(BOXES, [0.9, 0.8], CLASSES[::-1], BOXES, CLASSES)
    s = wrong.summary()
    assert s["map50"] == 0.0 and s["confused_pairs"][0]["count"] == 1


def test_a_found_index_hidden_in_part_counts_neither_way():
    """A detection of an index the scene left unlabelled because a neighbour hides part of it (a
    second ace of spades, scored above the labelled one) is not a false positive; of another card
    there, or with no such index, it is."""
    from services.detector.metrics import Evaluator

    found = np.vstack([BOXES, [[400, 300, 420, 340]]])
    ace = DETECTOR_CLASSES.index("AS")

    def map50(hidden_classes) -> float:
        ev = Evaluator()
        ev.add(found, [0.9, 0.8, 0.95], CLASSES + [ace], BOXES, CLASSES, found[2:] + 1, hidden_classes)
        return ev.summary()["map50"]

    assert map50([ace]) == pytest.approx(1.0)
    assert map50([DETECTOR_CLASSES.index("AC")]) < 0.9
    assert map50([]) < 0.9


def test_training_ignores_the_cells_of_an_index_hidden_in_part():
    """The objectness loss does not depend on what the net says at the cells an ignored box (an
    index hidden in part, or cut by the crop) would own, and does elsewhere."""
    from services.detector.model import CornerNet
    from services.detector.train import detection_loss

    torch.manual_seed(0)
    x = torch.rand(1, 3, 128, 128)
    gt = (torch.tensor([[10.0, 10.0, 30.0, 50.0]]), torch.tensor([CLASSES[0]]))
    ignored = torch.tensor([[80.0, 70.0, 100.0, 110.0]])
    net = CornerNet(width=16)

    def loss(ignore: torch.Tensor, at: tuple[int, int]) -> float:  # with level P3's logits changed at cell ``at``
        outputs = [(r.detach().clone(), c.detach().clone()) for r, c in net(x)]
        outputs[0][1][0, 0, at[1] // 8, at[0] // 8] += 5.0
        return float(detection_loss(outputs, [(*gt, ignore)])[1])

    none = torch.zeros((0, 4))
    inside = [(90, 90), (85, 75), (95, 105)]  # cells of the ignored box
    assert max(loss(ignored, at) for at in inside) - min(loss(ignored, at) for at in inside) < 1e-6
    assert max(loss(none, at) for at in inside) - min(loss(none, at) for at in inside) > 1e-3
    assert abs(loss(ignored, (60, 20)) - loss(ignored, inside[0])) > 1e-3  # a cell of neither box still counts


def test_short_training_run_exports_a_loadable_model(tmp_path):
    from services.detector.synthetic import write_yolo_dataset
    from services.detector.train import TrainSettings, train

    data = write_yolo_dataset(tmp_path / "data", 6, seed=3, progress=False).parent
    result = train(TrainSettings(train=[str(data)], val=str(data), out=str(tmp_path / "run"), epochs=1,
                                 steps_per_epoch=2, batch=2, threads=1, val_images=2), log=lambda *_: None)
    model = Model(result["onnx"])
    assert model.input_hw == (480, 640) and model.layout is None
    model.detect(np.zeros((480, 640, 3), np.uint8))
    assert model.layout is Layout.YOLOV8
    assert (tmp_path / "run" / "training.png").exists() and (tmp_path / "run" / "log.csv").read_text().startswith("epoch")


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_run_in_either_precision_exports_the_net_it_trained(tmp_path, precision):
    """The bfloat16 forward trains float32 weights (channels-last in training), and the exported
    ONNX computes what they compute."""
    import onnxruntime as ort

    from services.detector.model import CornerNet, Exported
    from services.detector.synthetic import write_yolo_dataset
    from services.detector.train import TrainSettings, train, width_of

    data = write_yolo_dataset(tmp_path / "data", 4, seed=5, progress=False).parent
    result = train(TrainSettings(train=[str(data)], val=None, out=str(tmp_path / "run"), epochs=1, steps_per_epoch=2,
                                 batch=2, crop=160, threads=1, precision=precision), log=lambda *_: None)
    weights = torch.load(result["pt"], weights_only=False)["ema"]
    assert all(w.dtype != torch.bfloat16 for w in weights.values())
    net = CornerNet(52, width_of(weights)).eval()
    net.load_state_dict(weights)
    x = torch.rand(1, 3, 480, 640, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = Exported(net, 480, 640)(x).numpy()
    got = ort.InferenceSession(result["onnx"]).run(None, {"images": x.numpy()})[0]
    assert np.allclose(got, expected, atol=1e-3)


def test_an_unknown_precision_is_refused_before_anything_is_written(tmp_path, capsys):
    from services.core.errors import ConfigError
    from services.detector.cli import main
    from services.detector.synthetic import write_yolo_dataset
    from services.detector.train import TrainSettings, train

    with pytest.raises(ConfigError, match="precision 'fp16'.*auto, bf16, fp32"):
        train(TrainSettings(train=[], val=None, out=str(tmp_path / "run"), precision="fp16"), log=lambda *_: None)
    data = write_yolo_dataset(tmp_path / "data", 2, seed=5, progress=False).parent
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--precision", "fp16"]) == 2
    assert "precision 'fp16'" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_stopped_training_run_resumes_as_if_it_had_not_stopped(tmp_path):
    from services.detector.synthetic import write_yolo_dataset
    from services.detector.train import TrainSettings, resume_settings, train

    data = write_yolo_dataset(tmp_path / "data", 4, seed=5, progress=False).parent

    def settings(out):
        return TrainSettings(train=[str(data)], val=None, out=str(tmp_path / out), epochs=2, steps_per_epoch=2,
                             batch=2, crop=160, threads=1)

    train(settings("straight"), log=lambda *_: None)

    def crash_after_first_epoch(line):
        if '"epoch": 1' in line:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(settings("stopped"), log=crash_after_first_epoch)
    resumed = train(resume_settings(tmp_path / "stopped" / "last.pt"), log=lambda *_: None)
    assert [r["epoch"] for r in resumed["history"]] == [1, 2]
    straight = torch.load(tmp_path / "straight" / "cards-detector.pt", weights_only=False)["ema"]
    again = torch.load(tmp_path / "stopped" / "cards-detector.pt", weights_only=False)["ema"]
    for name, value in straight.items():
        assert torch.allclose(value.float(), again[name].float(), atol=1e-6), name


def test_a_fine_tune_leaves_its_frozen_parts_as_the_base_model_has_them(tmp_path):
    """Frozen parts keep the --from model's weights and normalisation statistics; the rest trains.
    A part the detector does not have is refused by name before anything is written."""
    from services.core.errors import ConfigError
    from services.detector.synthetic import write_yolo_dataset
    from services.detector.train import TrainSettings, train

    data = write_yolo_dataset(tmp_path / "data", 4, seed=5, progress=False).parent

    def settings(out, **kw):
        return TrainSettings(train=[str(data)], val=None, out=str(tmp_path / out), epochs=1, steps_per_epoch=2,
                             batch=2, crop=160, threads=1, onnx=False, **kw)

    base = train(settings("base"), log=lambda *_: None)["pt"]
    tuned = train(settings("tuned", init=base, lr=1e-2, frozen=("stem", "p3")), log=lambda *_: None)["pt"]
    before = torch.load(base, weights_only=False)["ema"]
    after = torch.load(tuned, weights_only=False)["ema"]
    weights = [name for name, value in before.items() if value.is_floating_point()]
    unchanged = {name for name in weights if torch.allclose(before[name], after[name], rtol=0, atol=1e-6)}
    frozen = {name for name in weights if name.startswith(("stem.", "p3."))}
    assert frozen <= unchanged  # the running average of a weight that stays is itself, to float rounding
    assert not unchanged & {name for name in weights if name.startswith("p4.")}  # the part after them trains
    with pytest.raises(ConfigError, match="frozen head: not a part of the detector.*stem, p3, p4"):
        train(settings("refused", init=base, frozen=("stem", "head")), log=lambda *_: None)
    assert not (tmp_path / "refused").exists()


def test_the_shipped_rack_model_reads_a_twin_photo_through_the_service(sessions, tmp_path):
    """A JPEG of a dealt rack in, through Zenoh: the 13 cards, each in its slot, and the
    annotated picture written and published."""
    import cv2
    from dataclasses import replace

    from services.core.config import CellConfig
    from services.core.zservice import Binary, Client, wait_until
    from services.detector.service import DetectorService
    from tests.conftest import twin_rack_photo

    config = CellConfig()
    config = replace(config, detector=replace(config.detector, annotated_dir=str(tmp_path)))
    photo, cards = twin_rack_photo(11, nudge=(3, -3, 0, 0, 0, 0))
    service_session = sessions()
    service = DetectorService(service_session, config)
    watcher = sessions()
    published = []
    watcher.declare_subscriber(f"{config.prefix}/detector/annotated", published.append)
    # the subscription reaches the service's session through the router a moment later (once, on a
    # loaded CPU, after the picture had gone out)
    probe = service_session.declare_publisher(f"{config.prefix}/detector/annotated")
    assert wait_until(lambda: probe.matching_status.matching, timeout=10)
    probe.undeclare()
    try:
        jpeg = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        reply = Client(sessions(), config.prefix).call("detector", "detect", Binary(jpeg), timeout=30)
    finally:
        service.close()
    assert reply["ok"], reply["problem"]
    assert [(c["slot"], c["card"]) for c in reply["cards"]] == [(i, str(card)) for i, card in enumerate(cards)]
    assert service.reader.model.input_hw == (192, 640)  # the rack model, not the full-frame one
    assert cv2.imread(reply["annotated"]) is not None
    assert wait_until(lambda: published, timeout=5)
    assert bytes(published[-1].payload.to_bytes())[:2] == b"\xff\xd8"


def test_train_resume_names_a_missing_or_unresumable_checkpoint(tmp_path, capsys):
    from services.detector.cli import main

    assert main(["train", "--resume", str(tmp_path / "gone.pt")]) == 2
    assert "gone.pt: no such checkpoint" in capsys.readouterr().err
    assert main(["train", "--resume", str(SHIPPED_MODEL.with_suffix(".pt"))]) == 2
    assert "not a resumable checkpoint" in capsys.readouterr().err


def test_a_widened_detector_computes_what_the_narrow_one_did():
    from services.detector.model import CornerNet, flatten, widen

    torch.manual_seed(0)
    narrow = CornerNet(52, 16)
    for _ in range(2):  # running statistics that are not the defaults
        narrow(torch.rand(2, 3, 64, 96))
    wide = widen(narrow, 24)
    assert wide.width == 24 and sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in narrow.parameters())
    x = torch.rand(2, 3, 64, 96)
    for mode in ("eval", "train"):
        getattr(narrow, mode)(), getattr(wide, mode)()
        for a, b in zip(flatten(narrow(x)), flatten(wide(x))):
            assert torch.allclose(a, b, atol=1e-5), mode
    with pytest.raises(ValueError, match="cannot narrow"):
        widen(wide, 16)


def test_fine_tuning_keeps_the_models_width_and_refuses_to_narrow_it(tmp_path, capsys):
    from services.detector.cli import main
    from services.detector.model import width_of
    from services.detector.synthetic import write_yolo_dataset

    data = tmp_path / "data"
    write_yolo_dataset(data, 2, seed=1, progress=False)
    shipped_width = width_of(torch.load(SHIPPED_MODEL.with_suffix(".pt"), weights_only=False)["ema"])
    args = ["train", "--data", str(data), "--epochs", "1", "--steps", "1", "--batch", "2", "--threads", "1",
            "--from", str(SHIPPED_MODEL)]
    assert main([*args, "--out", str(tmp_path / "narrow"), "--width", "32"]) == 2
    assert f"cannot be fine-tuned at width 32 (--width must be at least {shipped_width})" in capsys.readouterr().err
    assert not (tmp_path / "narrow").exists()
    assert main([*args, "--out", str(tmp_path / "run")]) == 0
    assert torch.load(tmp_path / "run" / "cards-detector.pt", weights_only=False)["width"] == shipped_width


def test_train_from_a_model_leaves_the_parts_it_is_told_as_they_are_and_refuses_others(tmp_path, capsys):
    from services.detector.cli import main
    from services.detector.synthetic import write_yolo_dataset

    data = tmp_path / "data"
    write_yolo_dataset(data, 2, seed=1, progress=False)
    args = ["train", "--data", str(data), "--epochs", "1", "--steps", "1", "--batch", "2", "--threads", "1", "--lr", "0.1"]
    assert main([*args, "--from", str(SHIPPED_MODEL), "--out", str(tmp_path / "run"), "--frozen", "stem", "p3"]) == 0
    before = torch.load(SHIPPED_MODEL.with_suffix(".pt"), weights_only=False)["ema"]
    after = torch.load(tmp_path / "run" / "cards-detector.pt", weights_only=False)["ema"]
    changed = {n.split(".")[0] for n, v in before.items() if v.is_floating_point() and not torch.allclose(v, after[n], atol=1e-6)}
    assert "p4" in changed and not changed & {"stem", "p3"}, changed
    assert main([*args, "--from", str(SHIPPED_MODEL), "--out", str(tmp_path / "bad"), "--frozen", "neck"]) == 2
    assert "frozen neck: not a part of the detector to freeze (stem, p3, p4)" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "new"), "--frozen", "stem"]) == 2
    assert "frozen stem: only the parts of a --from model can be left as they are" in capsys.readouterr().err
    assert main([*args, "--from", str(SHIPPED_MODEL), "--decks", "knoll", "--minutes", "1", "--out", str(tmp_path / "deck"),
                 "--frozen", "stem"]) == 2
    assert "train --frozen goes with --from and --data" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in ("bad", "new", "deck"))


def test_onnx_runtime_and_opencv_dnn_read_the_same_model_alike(tmp_path):
    """The runtime switch: the same ONNX file through both runtimes gives the same detections, and
    the service's reader runs the detector and the corner classifier each in the runtime the
    config names for it."""
    from dataclasses import replace

    from services.core.config import CellConfig
    from services.detector.service import RackReader
    from tests.conftest import twin_rack_photo

    photo, cards = twin_rack_photo(5)
    reads = {}
    for runtime, other in (("onnxruntime", "opencv"), ("opencv", "onnxruntime")):
        config = CellConfig()
        config = replace(config, detector=replace(config.detector, runtime=runtime, corner_runtime=other))
        reader = RackReader(config)
        assert (reader.model.runtime, reader.corner_classifier.runtime) == (runtime, other)
        reads[runtime] = reader.read(photo)[0]
    a, b = reads["onnxruntime"], reads["opencv"]
    assert a["ok"] and [c["card"] for c in a["cards"]] == [c["card"] for c in b["cards"]] == [str(c) for c in cards]
    assert np.allclose([c["confidence"] for c in a["cards"]], [c["confidence"] for c in b["cards"]], atol=1e-3)


class _Watching:
    """A rack reader that notes a digest of each photo it is given; with no ``reader``, it then refuses
    the photo, as a reader that never reads would, so that every deal takes all its photos; ``keep``: it
    keeps the photos too."""

    def __init__(self, reader=None, keep=False):
        self.reader, self.seen, self.photos, self.keep = reader, [], [], keep

    def read(self, photo):
        import hashlib

        self.seen.append(hashlib.sha1(photo.tobytes()).hexdigest())
        if self.keep:
            self.photos.append(photo)
        return self.reader.read(photo) if self.reader else ({"ok": False, "problem": "refused"}, None)


def test_the_rack_read_bench_deals_each_reader_the_same_photos_whichever_readers_ran():
    """A reader's figures are comparable across runs with other readers: another reader taking more
    photos of a deal does not change the deals that follow."""
    from services.core.config import CellConfig
    from services.detector.evaluation import rack_read_rates
    from services.detector.service import RackReader

    reader = RackReader(CellConfig())
    alone, beside = _Watching(reader), _Watching(reader)
    rack_read_rates({"reader": alone}, 2, seed=7, progress=False)
    refusing = _Watching()
    rates = rack_read_rates({"refusing": refusing, "reader": beside}, 2, seed=7, progress=False)
    assert len(refusing.seen) == 6 and rates["refusing"]["first_photo_rate"] == 0
    assert rates["refusing"]["first_refusals"] == {"refused": 2}
    assert beside.seen == alone.seen and len(set(alone.seen)) == len(alone.seen)


def test_the_rack_read_bench_with_highlights_washes_out_an_index_or_two_of_each_first_photo():
    """With ``highlights`` the first photo of each deal has a lamp's highlight over one or two slots'
    indices (the faces' masking is measured on these); the nudged photos after it need not."""
    from services.core.config import CellConfig
    from services.core.decks import resolve_deck
    from services.detector.evaluation import highlight_points, rack_read_rates
    from services.detector.faces import index_centre_mm
    from sim.twin import Twin

    config = CellConfig()
    twin = Twin(config)
    try:
        index_pixels = twin.geometry.slot_index_pixels(config.camera.intrinsics, index_centre_mm(resolve_deck(config.sim.deck)))
    finally:
        twin.close()
    for seed in range(20):
        points = highlight_points(np.random.default_rng(seed), index_pixels)
        near = np.linalg.norm(points[:, None] - index_pixels[None], axis=-1).argmin(1)
        assert len(points) in (1, 2) and len(set(near)) == len(points)
        assert (np.abs(points - index_pixels[near]) <= 10).all()

    def lit_indices(photo):  # slots whose index window outshines the rack's median one by far
        level = np.array([photo[int(y) - 6:int(y) + 6, int(x) - 6:int(x) + 6].min(-1).mean() for x, y in index_pixels])
        return int((level > np.median(level) + 80).sum())

    def first_photos_lit(highlights):
        keeper = _Watching(keep=True)
        rack_read_rates({"keeper": keeper}, 4, seed=7, progress=False, highlights=highlights)
        assert len(keeper.photos) == 12
        return [lit_indices(photo) for photo in keeper.photos[::3]]

    assert all(n in (1, 2) for n in first_photos_lit(True))
    assert sum(first_photos_lit(False)) <= 1  # the random light alone seldom does it


def test_the_rack_read_bench_counts_alike_refusals_together_whatever_their_slot_cards_and_figures():
    from services.detector.evaluation import problem_kind

    kinds = {problem_kind(p) for p in ("slot 12: the detector read 10H, the corner check reads JH (0.91 < 0.97 to read it alone)",
                                       "slot 0: the detector read AC, the corner check reads KC (0.5 < 0.97 to read it alone)")}
    assert kinds == {"the detector read X, the corner check reads X (X < X to read it alone)"}
    assert problem_kind("QS read in slots 3 and 7") == "X read in slots X and X"
    assert problem_kind("slot 4: no corner index found") != problem_kind("slot 4: the corner check is unsure (9H 0.41 < 0.50)")
