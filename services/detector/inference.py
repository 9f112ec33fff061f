"""YOLO ONNX models through ONNX Runtime or OpenCV's DNN module (``detector.runtime``): YOLOv5,
YOLOv8/YOLO11 and end-to-end exports, told apart by output shape; class names from the model's
metadata, a names file, or the Roboflow playing-cards order, mapped to the project's cards."""
from __future__ import annotations

import ast
import json
import threading
from pathlib import Path

import cv2
import numpy as np

from services.core.cards import DETECTOR_CLASSES, card_from_class_name, class_index
from services.core.config import RUNTIMES
from services.core.errors import CardError, ConfigError
from .decode import Detections, Letterbox, Layout, decode, detect_layout, nms, to_blob


SHIPPED_MODEL = Path(__file__).with_name("weights") / "cards-detector.onnx"  # 480 x 640 input
# the same weights for a 192 x 640 input: the two rows' strips of a photo stacked, at under half the cost
SHIPPED_RACK_MODEL = SHIPPED_MODEL.with_name("cards-detector-rack.onnx")
# trained on real deck faces too (15 decks, real light): the rack reader's default, its reads
# decided with the corner classifier (corners.py); the drawn-style models read the drawn styles
SHIPPED_DECKS_MODEL = SHIPPED_MODEL.with_name("cards-decks.onnx")
SHIPPED_DECKS_RACK_MODEL = SHIPPED_MODEL.with_name("cards-decks-rack.onnx")
SHIPPED_NAMES = {p.stem: p for p in (SHIPPED_MODEL, SHIPPED_RACK_MODEL, SHIPPED_DECKS_MODEL, SHIPPED_DECKS_RACK_MODEL)}


def model_path(spec: str | Path) -> Path:
    """A model file from a path, or the name of a shipped model (``cards-decks-rack``)."""
    return SHIPPED_NAMES.get(str(spec), Path(spec))


def existing(path: Path, what: str) -> Path:
    """``path`` if it is a file; else a ConfigError naming it (a name the file system refuses too)."""
    try:
        found = path.is_file()
    except OSError as exc:  # a name too long, ...
        raise ConfigError(f"{what} {str(path)[:200]}: {exc.strerror}") from None
    if not found:
        raise ConfigError(f"{what} {path} not found")
    return path


def read_metadata(path: Path) -> tuple[dict, dict[str, tuple[int, int] | None]]:
    """(metadata_props, each input's (h, w) by name where fixed) of an ONNX file."""
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError, OSError, ... for a file that is not a model
        raise ConfigError(f"{path}: not an ONNX model ({str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    sizes = {}
    for graph_input in model.graph.input:
        dims = [d.dim_value for d in graph_input.type.tensor_type.shape.dim]
        sizes[graph_input.name] = (dims[2], dims[3]) if len(dims) == 4 and dims[2] > 0 and dims[3] > 0 else None
    return meta, sizes


def parse_names(text: str) -> list[str]:
    """Names as Ultralytics writes them ("{0: 'a', ...}"), a JSON/Python list, or one per line."""
    text = text.strip()
    if text.startswith(("{", "[")):
        value = ast.literal_eval(text) if not text.startswith("[\"") else json.loads(text)
        return [value[k] for k in sorted(value)] if isinstance(value, dict) else list(value)
    return [line.strip() for line in text.splitlines() if line.strip()]


class _OpenCVNet:
    def __init__(self, source: Path | bytes):
        self.net = cv2.dnn.readNetFromONNX(np.frombuffer(source, np.uint8) if isinstance(source, bytes) else str(source))

    def run(self, blob) -> np.ndarray:
        """The output for one input's ``blob``, or for a dict of blobs by input name."""
        for name, value in (blob.items() if isinstance(blob, dict) else [("", blob)]):
            self.net.setInput(value, name)
        return self.net.forward()


class _OrtNet:
    def __init__(self, source: Path | bytes):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.log_severity_level = 3
        # no busy-waiting for more work after a run: it took the cores from the OpenCV DNN net
        # running next (a detector + classifier read took 32 ms with it, 22 ms without)
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = onnxruntime.InferenceSession(source if isinstance(source, bytes) else str(source), options,
                                                    providers=["CPUExecutionProvider"])
        self.input = self.session.get_inputs()[0].name

    def run(self, blob) -> np.ndarray:
        return self.session.run(None, blob if isinstance(blob, dict) else {self.input: blob})[0]


def open_net(path: Path, runtime: str, model: bytes | None = None):
    """The model's network in ``runtime`` (``model``: a serialised part of the file at ``path``);
    a file the runtime cannot load is a ConfigError naming it."""
    if runtime not in RUNTIMES:
        raise ConfigError(f"unknown detector runtime {runtime!r} (expected one of {', '.join(RUNTIMES)})")
    try:
        return (_OrtNet if runtime == "onnxruntime" else _OpenCVNet)(path if model is None else model)
    except Exception as exc:  # each runtime raises its own types for a broken file
        raise ConfigError(f"{path}: not a model {runtime} can load ({str(exc).splitlines()[0][:200]})") from None


class Model:
    """One loaded model. ``detect`` returns raw detections (NMS applied, no rack filters) in the
    image's pixels with the project's class indices (DETECTOR_CLASSES order)."""

    def __init__(self, path: str | Path = "", names_file: str | Path | None = None,
                 input_hw: tuple[int, int] | None = None, runtime: str = "onnxruntime"):
        path = existing(model_path(path) if path else SHIPPED_MODEL, "detector model")
        meta, sizes = read_metadata(path)
        graph_hw = next(iter(sizes.values()), None)
        if names_file:
            names = parse_names(Path(names_file).read_text())
        elif "names" in meta:
            names = parse_names(meta["names"])
        else:
            names = list(DETECTOR_CLASSES)
        try:
            self.class_map = np.array([class_index(card_from_class_name(n)) for n in names], np.int64)
        except CardError as exc:
            raise ConfigError(f"{path}: a class name of the model is not a card ({exc})") from None
        imgsz = ast.literal_eval(meta["imgsz"]) if "imgsz" in meta else None
        self.input_hw = input_hw or graph_hw or (tuple(imgsz) if isinstance(imgsz, (list, tuple)) else (imgsz, imgsz)
                                                 if imgsz else (640, 640))
        self.path = path
        self.meta = meta
        self.runtime = runtime
        self.net = open_net(path, runtime)
        self._lock = threading.Lock()  # one forward at a time per net
        self.layout: Layout | None = None

    def forward(self, image: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        lb = Letterbox.fit(image.shape[:2], self.input_hw)
        blob = to_blob(lb.apply(image, self.input_hw))
        with self._lock:
            out = self.net.run(blob)
        return out, lb

    def detect(self, image: np.ndarray, confidence: float = 0.1, iou: float = 0.45) -> Detections:
        out, lb = self.forward(image)
        if self.layout is None:
            self.layout = detect_layout(tuple(out.shape), len(self.class_map))
        dets = nms(decode(out, self.layout, confidence), iou, class_aware=True)
        return Detections(lb.unmap(dets.boxes), dets.scores, self.class_map[dets.classes])
