"""Training the project's own detector on the CPU, and its export to ONNX (YOLOv8 layout).

Deterministic given the seed: data order, crops and initial weights come from seeded RNGs.
Writes to ``out``: ``last.pt`` after every epoch (weights, optimizer, history: ``resume`` goes on
from it exactly as if the run had not stopped), ``log.jsonl`` and ``log.csv`` (losses and mAP per
epoch), ``training.png`` (the curves), and the exported model.
"""
from __future__ import annotations

import copy
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from services.core.cards import DETECTOR_CLASSES
from services.core.errors import ConfigError
from .dataset import Item, load_dataset
from .decode import Layout, decode, nms
from .metrics import Evaluator
from .model import (_CLASS_TO_INDEX, RANKS, STRIDES, CornerNet, Exported, flatten, grid_points, ltrb_to_boxes,
                    widen, width_of)

EXPORT_HW = (480, 640)
DEFAULT_WIDTH = 64
FROZEN_PARTS = ("stem", "p3", "p4")  # CornerNet's backbone, first to last, that a fine-tune may leave as it is


@dataclass
class TrainSettings:
    train: list[str]
    val: str | None
    out: str
    epochs: int = 12
    batch: int = 16
    crop: int = 320
    lr: float = 3e-3
    seed: int = 0
    width: int = 0  # 0: the width of the --from model, or DEFAULT_WIDTH
    threads: int = 2
    steps_per_epoch: int = 0  # 0: one crop per training image per epoch
    val_images: int = 200
    init: str | None = None  # fine-tune from this checkpoint (.pt, or an .onnx with a .pt beside it)
    resume: str | None = None  # a run's last.pt: go on from the epoch it ended
    synthetic: str | None = None  # mixed in with ``synthetic_ratio`` (share of each batch)
    synthetic_ratio: float = 0.0
    minutes: float = 0.0  # a wall-time budget for the steps: the schedule follows the clock, the run stops on time
    export_hw: tuple[int, int] = EXPORT_HW
    model_name: str = "cards-detector"
    freeze_norm: bool = False  # keep the --from model's normalisation statistics (short fine-tunes on little data)
    frozen: tuple[str, ...] = ()  # parts of the --from model (FROZEN_PARTS) trained on no further
    onnx: bool = True  # export the ONNX model at the end (a fine-tune that blends the weights first exports its own)
    # the forward pass in bfloat16 ("bf16"; weights, optimiser and loss stay float32) or not ("fp32");
    # "auto": bf16 where the CPU computes it natively (training_precision)
    precision: str = "auto"
    extra: dict = field(default_factory=dict)


PRECISIONS = ("auto", "bf16", "fp32")


def training_precision(choice: str) -> str:
    """"bf16" or "fp32" for a ``precision`` setting. On this project's 2-core AVX512-BF16 CPU a
    fine-tune's step (16 crops of 320 px, data included) took 287-502 ms in float32 and 220-330 ms in
    bfloat16 with channels-last weights, the two taking turns (``bench/bench_training.py``, MODEL_CARD.md
    session 29); where the CPU has no bfloat16 arithmetic it is emulated, and slower."""
    if choice not in PRECISIONS:
        raise ConfigError(f"precision {choice!r}: expected one of {', '.join(PRECISIONS)}")
    if choice == "auto":
        return "bf16" if torch.ops.mkldnn._is_mkldnn_bf16_supported() else "fp32"
    return choice


def for_training(net: torch.nn.Module, bf16: bool) -> torch.nn.Module:
    """``net`` laid out for a bfloat16 forward (oneDNN's bfloat16 convolutions are fastest on
    channels-last tensors) where ``bf16``; as it is otherwise."""
    return net.to(memory_format=torch.channels_last) if bf16 else net


def forward(net: torch.nn.Module, x: torch.Tensor, bf16: bool):
    """``net(x)`` in a bfloat16 autocast where ``bf16``, its outputs (tensors, or tuples and lists
    of them) in float32 for the loss."""
    with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        outputs = net(x)
    return _float32(outputs)


def _float32(outputs):
    return outputs.float() if isinstance(outputs, torch.Tensor) else type(outputs)(_float32(o) for o in outputs)


# --- data ----------------------------------------------------------------------------------
def random_crop(rng: np.random.Generator, image: np.ndarray, boxes: np.ndarray, classes: np.ndarray, size: int,
                hidden: np.ndarray = np.zeros((0, 4), np.float32)):
    """A random square crop at a random scale, resized to ``size``; returns it, the boxes it keeps
    whole (90 %), their classes, and the boxes to ignore: those it cuts, and the ``hidden`` ones
    (partly hidden indices), each clipped to it."""
    h, w = image.shape[:2]
    scale = math.exp(rng.uniform(math.log(0.7), math.log(1.4)))
    side = size / scale
    x0 = rng.uniform(min(0.0, w - side), max(0.0, w - side))
    y0 = rng.uniform(min(0.0, h - side), max(0.0, h - side))
    M = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]], np.float32)
    out = cv2.warpAffine(image, M, (size, size), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR,
                         borderValue=(114, 114, 114))
    shift = np.array([x0, y0, x0, y0], np.float32) * scale
    b = boxes * scale - shift
    clipped = np.clip(b, 0, size)
    area = (b[:, 2:] - b[:, :2]).prod(1)
    keep = (clipped[:, 2:] - clipped[:, :2]).clip(0).prod(1) >= 0.9 * area
    ignored = np.vstack([clipped[~keep], np.clip(hidden * scale - shift, 0, size)]).astype(np.float32)
    ignored = ignored[((ignored[:, 2:] - ignored[:, :2]) > 0).all(1)]
    return out, clipped[keep], classes[keep], ignored


class Batches:
    """Seeded batches of crops from one or two datasets."""

    def __init__(self, items: list[Item], synthetic: list[Item] | None, settings: TrainSettings):
        self.items, self.synthetic, self.s = items, synthetic or [], settings

    def epoch(self, epoch: int):
        s = self.s
        rng = np.random.default_rng([s.seed, epoch])
        steps = s.steps_per_epoch or max(1, len(self.items) // s.batch)
        n_syn = int(round(s.batch * s.synthetic_ratio)) if self.synthetic else 0
        for _ in range(steps):
            picks = [self.items[i] for i in rng.integers(0, len(self.items), s.batch - n_syn)]
            picks += [self.synthetic[i] for i in rng.integers(0, len(self.synthetic), n_syn)] if n_syn else []
            images, targets = [], []
            for item in picks:
                img = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
                img, boxes, classes, ignored = random_crop(rng, img, item.boxes, item.classes, s.crop, item.hidden_boxes)
                images.append(img)
                targets.append((torch.from_numpy(boxes), torch.from_numpy(classes), torch.from_numpy(ignored)))
            x = torch.from_numpy(np.stack(images)[..., ::-1].copy()).permute(0, 3, 1, 2).float().div(255)
            yield x, targets


# --- assignment and loss -------------------------------------------------------------------
def assign(points, strides, gt_boxes, radius: float = 2.5):
    """Centre-prior assignment: a cell is positive for a box when its centre lies inside the box,
    within ``radius`` strides of the box centre, on the level that suits the box size; a cell
    claimed by several boxes goes to the smallest. Returns (gt index per cell or -1)."""
    n = points.shape[0]
    owner = torch.full((n,), -1, dtype=torch.long)
    if len(gt_boxes) == 0:
        return owner
    wh = gt_boxes[:, 2:] - gt_boxes[:, :2]
    centre = (gt_boxes[:, :2] + gt_boxes[:, 2:]) / 2
    level_stride = torch.where(wh.max(1).values <= 64, float(STRIDES[0]), float(STRIDES[1]))
    inside = ((points[:, None] > gt_boxes[None, :, :2]) & (points[:, None] < gt_boxes[None, :, 2:])).all(-1)
    near = ((points[:, None] - centre[None]).abs() < radius * strides[:, None, None]).all(-1)
    on_level = strides[:, None] == level_stride[None]
    ok = inside & near & on_level
    # every box gets at least its nearest cell on its level
    dist = ((points[:, None] - centre[None]) ** 2).sum(-1) + (~on_level) * 1e12
    ok[dist.argmin(0), torch.arange(len(gt_boxes))] = True
    area = wh.prod(1)
    cost = torch.where(ok, area[None].expand(n, -1), torch.full_like(dist, float("inf")))
    best = cost.min(1)
    owner[torch.isfinite(best.values)] = best.indices[torch.isfinite(best.values)]
    return owner


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    lt, rb = torch.max(a[:, :2], b[:, :2]), torch.min(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    union = (a[:, 2:] - a[:, :2]).prod(1) + (b[:, 2:] - b[:, :2]).prod(1) - inter
    iou = inter / union.clamp(min=1e-6)
    enclose = (torch.max(a[:, 2:], b[:, 2:]) - torch.min(a[:, :2], b[:, :2])).prod(1)
    return iou - (enclose - union) / enclose.clamp(min=1e-6)


def detection_loss(outputs, targets):
    """Objectness BCE on every cell but those an ignored box (an index hidden in part) would own,
    rank and suit cross-entropy and GIoU on the positives. ``targets``: per image (boxes, classes,
    ignored boxes)."""
    ltrb, logits = flatten(outputs)
    h, w = outputs[0][0].shape[2] * STRIDES[0], outputs[0][0].shape[3] * STRIDES[0]
    points, strides = grid_points(h, w)
    boxes = ltrb_to_boxes(ltrb, points, strides)
    obj_target = torch.zeros(logits.shape[:2])
    obj_weight = torch.ones(logits.shape[:2])
    pred_pos, gt_pos, logit_pos, cls_pos = [], [], [], []
    for b, (gt_boxes, gt_classes, ignored) in enumerate(targets):
        owner = assign(points, strides, gt_boxes)
        pos = owner >= 0
        obj_target[b, pos] = 1.0
        obj_weight[b, (assign(points, strides, ignored) >= 0) & ~pos] = 0.0
        pred_pos.append(boxes[b, pos])
        gt_pos.append(gt_boxes[owner[pos]])
        logit_pos.append(logits[b, pos])
        cls_pos.append(gt_classes[owner[pos]])
    n_pos = max(1, int(obj_target.sum()))
    obj_loss = F.binary_cross_entropy_with_logits(logits[..., 0], obj_target, obj_weight, reduction="sum") / n_pos
    pred_pos, gt_pos, logit_pos = torch.cat(pred_pos), torch.cat(gt_pos), torch.cat(logit_pos)
    card = _CLASS_TO_INDEX[torch.cat(cls_pos)]  # detector class -> Card.index = rank * 4 + suit
    if len(pred_pos):
        cls_loss = F.cross_entropy(logit_pos[:, 1:1 + RANKS], card // 4) + F.cross_entropy(logit_pos[:, 1 + RANKS:], card % 4)
        box_loss = (1 - giou(pred_pos, gt_pos)).mean()
    else:
        cls_loss = box_loss = logits.sum() * 0
    cls_total = obj_loss + cls_loss
    return cls_total + 5.0 * box_loss, cls_total.detach(), box_loss.detach()


# --- evaluation ------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(net: CornerNet, items: list[Item], hw=EXPORT_HW) -> dict:
    """mAP of ``net`` on dataset items, through the same decode and NMS as the service."""
    from .decode import Letterbox

    was_training = net.training
    net.eval()
    head = Exported(net, *hw)
    ev = Evaluator()
    for item in items:
        image = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
        lb = Letterbox.fit(image.shape[:2], hw)
        x = torch.from_numpy(lb.apply(image, hw)[..., ::-1].copy()).permute(2, 0, 1)[None].float().div(255)
        dets = nms(decode(head(x).numpy(), Layout.YOLOV8, 0.001, top_k=3000), 0.45)
        dets = dets.take(np.arange(min(300, len(dets))))
        ev.add(lb.unmap(dets.boxes), dets.scores, dets.classes, item.boxes, item.classes, item.hidden_boxes,
               item.hidden_classes)
    net.train(was_training)
    return ev.summary()


# --- export ----------------------------------------------------------------------------------
def export_onnx(net: CornerNet, path: Path, hw=EXPORT_HW, names=DETECTOR_CLASSES, extra: dict | None = None) -> Path:
    """Export with the decode inside, YOLOv8 layout, class names and stride in the metadata."""
    net = copy.deepcopy(net).eval()
    model = Exported(net, *hw)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, torch.zeros(1, 3, *hw), str(path), dynamo=False, opset_version=17,
                      input_names=["images"], output_names=["output0"])
    return write_metadata(path, {"names": str({i: n for i, n in enumerate(names)}), "stride": str(max(STRIDES)),
                                 "imgsz": str(list(hw)), "task": "detect",
                                 "description": "card corner-index detector (52 classes, Roboflow playing-cards order)"},
                          extra)


def write_metadata(path: Path, meta: dict, extra: dict | None = None) -> Path:
    """Replace an exported ONNX file's metadata with ``meta`` and ``extra`` (values as text)."""
    import onnx

    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for key, value in {**meta, "author": "poker-robot", **(extra or {})}.items():
        proto.metadata_props.add(key=key, value=str(value))
    onnx.save(proto, str(path))
    return path


def export_checkpoint(checkpoint: str | Path, out: str | Path, hw=EXPORT_HW, extra: dict | None = None) -> Path:
    """Export the EMA weights of a checkpoint (``last.pt`` of a run, even an unfinished one), with
    ``extra`` metadata."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    net = CornerNet(len(DETECTOR_CLASSES), width_of(state["ema"]))
    net.load_state_dict(state["ema"])
    meta = {"checkpoint": Path(checkpoint).name, "epoch": state.get("epoch", ""), **(extra or {})}
    if "train_wall_s_total" in state:
        meta["train_wall_s_total"] = round(state["train_wall_s_total"])
    return export_onnx(net, Path(out), hw, extra=meta)


# --- the loop --------------------------------------------------------------------------------
def _read_init(init: str) -> tuple[dict, float]:
    """The weights to fine-tune from, and the training time (s) already in them."""
    path = Path(init)
    if path.suffix == ".onnx":
        path = path.with_suffix(".pt")
    if not path.exists():
        raise FileNotFoundError(f"{init}: no checkpoint to start from (expected {path})")
    state = torch.load(path, map_location="cpu", weights_only=False)
    return state["ema"] if "ema" in state else state, float(state.get("train_wall_s_total", 0.0))


def _load_init(net: CornerNet, weights: dict) -> None:
    """Load ``weights`` into ``net``, widened to its width where they are narrower."""
    source = CornerNet(net.nc, width_of(weights))
    source.load_state_dict(weights)
    net.load_state_dict(widen(source, net.width).state_dict())


def resume_settings(checkpoint: str | Path) -> TrainSettings:
    """The settings of the run that wrote ``checkpoint`` (its ``last.pt``), set to resume from it."""
    if not Path(checkpoint).exists():
        raise FileNotFoundError(f"{checkpoint}: no such checkpoint")
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "optimizer" not in state or "settings" not in state:
        raise ConfigError(f"{checkpoint}: not a resumable checkpoint (no optimizer state; "
                         "it was written by an older version or is an exported model)")
    return TrainSettings(**{**state["settings"], "resume": str(checkpoint)})


def _ema_decay(updates: int) -> float:
    return 0.9995 * (1 - math.exp(-updates / 1000))


def update_ema(ema: torch.nn.Module, net: torch.nn.Module, updates: int) -> None:
    """Move the averaged weights towards ``net``'s after its ``updates``-th step."""
    d = _ema_decay(updates)
    with torch.no_grad():
        for e, p in zip(ema.state_dict().values(), net.state_dict().values()):
            e.copy_(e * d + p.detach() * (1 - d)) if e.dtype.is_floating_point else e.copy_(p)


def _lr_at(step: int, progress: float, base: float, warmup: int = 300) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine to 5 % of ``base`` as ``progress`` goes 0 to 1."""
    if step < warmup:
        return base * (step + 1) / warmup
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def train(settings: TrainSettings, log=print) -> dict:
    init, prior_wall_s = _read_init(settings.init) if settings.init and not settings.resume else (None, 0.0)
    if not settings.width:
        settings = replace(settings, width=width_of(init) if init else DEFAULT_WIDTH)
    if init and width_of(init) > settings.width:  # refused before anything is written
        raise ConfigError(f"{settings.init}: a width-{width_of(init)} detector cannot be fine-tuned at width "
                          f"{settings.width} (--width must be at least {width_of(init)})")
    s = settings
    unknown = sorted(set(s.frozen) - set(FROZEN_PARTS))
    if unknown:
        raise ConfigError(f"frozen {', '.join(unknown)}: not a part of the detector to freeze ({', '.join(FROZEN_PARTS)})")
    if s.frozen and not (s.init or s.resume):
        raise ConfigError(f"frozen {', '.join(s.frozen)}: only the parts of a --from model can be left as they are "
                          f"(a new detector's are random)")
    bf16 = training_precision(s.precision) == "bf16"
    torch.manual_seed(s.seed)
    torch.set_num_threads(s.threads)
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    items = [it for path in s.train for it in load_dataset(path)]
    synthetic = load_dataset(s.synthetic) if s.synthetic and s.synthetic_ratio > 0 else None
    val = load_dataset(s.val)[: s.val_images] if s.val else []
    net = CornerNet(len(DETECTOR_CLASSES), s.width)
    if init:
        _load_init(net, init)
    frozen = [getattr(net, part) for part in s.frozen]
    for part in frozen:
        part.requires_grad_(False)
    net = for_training(net, bf16)  # the batches are channels-last already
    ema = copy.deepcopy(net).eval()
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=s.lr, weight_decay=5e-4)
    batches = Batches(items, synthetic, s)
    steps_per_epoch = s.steps_per_epoch or max(1, len(items) // s.batch)
    total = steps_per_epoch * s.epochs
    history, first_epoch, elapsed = [], 0, 0.0
    if s.resume:
        state = torch.load(s.resume, map_location="cpu", weights_only=False)
        net.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        history, first_epoch, elapsed = state["history"], state["epoch"], state["elapsed_s"]
        prior_wall_s = state["prior_wall_s"]
    log(f"training on {len(items)} images ({sum(len(i.classes) for i in items)} boxes), "
        f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters, {s.epochs} epochs x {steps_per_epoch} steps, "
        f"the forward in {'bfloat16' if bf16 else 'float32'}"
        + (f", resuming after epoch {first_epoch}" if s.resume else ""))
    step, started = first_epoch * steps_per_epoch, time.time() - elapsed
    budget_s = s.minutes * 60
    warmup = min(300, total // 10) if budget_s else 300

    def progress() -> float:  # of the cosine, after the warm-up: by steps, or by the clock under a budget
        by_steps = (step - warmup) / max(1, total - warmup)
        return max(by_steps, (time.time() - started) / budget_s) if budget_s else by_steps

    for epoch in range(first_epoch, s.epochs):
        net.train()
        for part in frozen:
            part.eval()  # its normalisation statistics too
        if s.freeze_norm:
            for module in net.modules():
                if isinstance(module, torch.nn.BatchNorm2d):
                    module.eval()  # a few hundred images of one deck would drag the statistics off the others
        sums = np.zeros(3)
        i = -1
        for i, (x, targets) in enumerate(batches.epoch(epoch)):
            if budget_s and time.time() - started >= budget_s:
                break
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, progress(), s.lr, warmup)
            loss, cls_loss, box_loss = detection_loss(forward(net, x, bf16), targets)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            step += 1
            update_ema(ema, net, step)
            sums += [loss.item(), cls_loss.item(), box_loss.item()]
            _progress(epoch, s.epochs, i + 1, steps_per_epoch, sums / (i + 1), step - first_epoch * steps_per_epoch,
                      total - step, time.time() - started - elapsed,
                      (time.time() - started, budget_s) if budget_s else None)
        print(file=sys.stderr)
        done = max(1, i + 1)
        record = {"epoch": epoch + 1, "loss": sums[0] / done, "cls_loss": sums[1] / done,
                  "box_loss": sums[2] / done, "lr": opt.param_groups[0]["lr"], "steps": step,
                  "elapsed_s": round(time.time() - started, 1)}
        if val:
            metrics = evaluate(ema, val, s.export_hw)
            record.update(map50=metrics["map50"], map50_95=metrics["map50_95"])
        history.append(record)
        torch.save({"ema": ema.state_dict(), "model": net.state_dict(), "optimizer": opt.state_dict(),
                    "epoch": epoch + 1, "history": history, "elapsed_s": time.time() - started,
                    "prior_wall_s": prior_wall_s,
                    "settings": {**asdict(s), "resume": None}}, out / "last.pt")
        write_logs(out, history)
        log(json.dumps(record))
        if budget_s and time.time() - started >= budget_s:
            break
    wall_s = time.time() - started
    onnx_path = out / f"{s.model_name}.onnx"
    if s.onnx:
        export_onnx(ema, onnx_path, s.export_hw, extra={"seed": s.seed, "epochs": s.epochs, "train_wall_s": round(wall_s),
                                                        "train_wall_s_total": round(prior_wall_s + wall_s), **s.extra})
    torch.save({"ema": ema.state_dict(), "width": s.width, "train_wall_s_total": prior_wall_s + wall_s},
               out / f"{s.model_name}.pt")
    return {"onnx": str(onnx_path) if s.onnx else None, "pt": str(out / f"{s.model_name}.pt"), "history": history,
            "train_wall_s": round(wall_s, 1)}


def _progress(epoch, epochs, i, steps, means, done, left, elapsed, clock: tuple[float, float] | None = None) -> None:
    """One progress line; ``done`` steps took ``elapsed`` s in this process, ``left`` remain; under a
    wall-time budget (``clock``: seconds used, the budget) the run ends with the budget, the bar fills with it."""
    eta, share = elapsed / max(1, done) * left, i / steps
    if clock is not None:
        used, budget = clock
        eta, share = min(eta, max(0.0, budget - used)), max(share, used / budget)
    width = 24
    filled = min(width, int(width * share))
    print(f"\repoch {epoch + 1}/{epochs} [{'#' * filled}{'.' * (width - filled)}] {i}/{steps} "
          f"loss {means[0]:.3f} (cls {means[1]:.3f} box {means[2]:.3f}) "
          f"eta {int(eta // 60)}m{int(eta % 60):02d}s", end="", file=sys.stderr, flush=True)


DETECTOR_SERIES = (("loss", (200, 0, 0), True), ("cls_loss", (200, 150, 0), True), ("box_loss", (0, 150, 200), True),
                   ("map50", (0, 160, 0), False), ("map50_95", (0, 0, 200), False))


def write_logs(out: Path, history: list[dict], series=DETECTOR_SERIES, scores: str = "mAP") -> None:
    """``log.jsonl``, ``log.csv`` and ``training.png`` of a run's per-epoch records."""
    (out / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in history))
    keys = list(dict.fromkeys(k for r in history for k in r))
    (out / "log.csv").write_text(",".join(keys) + "\n" + "".join(
        ",".join(str(r.get(k, "")) for k in keys) + "\n" for r in history))
    cv2.imwrite(str(out / "training.png"), plot_history(history, series, scores))


def plot_history(history: list[dict], series=DETECTOR_SERIES, scores: str = "mAP", size=(900, 420)) -> np.ndarray:
    """Losses (left axis, log scale) and scores in 0..1 (right axis) per epoch, drawn with OpenCV;
    ``series``: (key, BGR colour, is a loss)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    m = 50
    cv2.rectangle(img, (m, m // 2), (w - m, h - m), (0, 0, 0), 1)
    epochs = [r["epoch"] for r in history]
    x_of = lambda e: m + (w - 2 * m) * (e - 1) / max(1, max(epochs) - 1)  # noqa: E731
    losses = [r[k] for r in history for k, _, is_loss in series if is_loss and k in r]
    lo, hi = math.log10(max(1e-4, min(losses))), math.log10(max(losses) + 1e-9)
    labels = []
    for k, colour, is_loss in series:
        pts = [(x_of(r["epoch"]), r[k]) for r in history if k in r]
        if not pts:
            continue
        if is_loss:
            ys = [h - m - (h - 1.5 * m) * (math.log10(max(v, 1e-4)) - lo) / max(1e-6, hi - lo) for _, v in pts]
        else:
            ys = [h - m - (h - 1.5 * m) * v for _, v in pts]
        poly = np.array([[int(x), int(y)] for (x, _), y in zip(pts, ys)], np.int32)
        cv2.polylines(img, [poly], False, colour, 2, cv2.LINE_AA)
        for p in poly:
            cv2.circle(img, tuple(int(v) for v in p), 3, colour, -1)
        labels.append((int(poly[-1][1]) - 6, f"{k} {pts[-1][1]:.3f}", colour))
    label_y = -1e9
    for y, text, colour in sorted(labels):  # lines that end close together get their labels apart
        label_y = max(y, label_y + 15)
        cv2.putText(img, text, (w - m - 160, int(label_y)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    cv2.putText(img, "epoch", (w // 2 - 20, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, f"losses (log)  /  {scores} (0..1)", (m, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    return img
