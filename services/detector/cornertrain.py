"""Training the corner classifier on the CPU (``poker-detector corners train``), and its export
to ONNX (``cards-corners.onnx``: [N, 3, h, w] crops of its view in, [N, 52] card probabilities
out; the view's name in the metadata).

A small plain CNN predicting rank and suit apart (P(card) = P(rank) x P(suit), as the detector's
head does), trained on the crops of :mod:`.cornerdata` with shifts, light and noise added on the
fly. Writes ``last.pt`` after every epoch (``--resume`` goes on from it), ``log.csv``,
``log.jsonl``, ``training.png`` (loss, accuracy on the validation folders) and the model.
"""
from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from services.core import optics
from services.core.cards import DETECTOR_CLASSES, parse_card
from services.core.config import Intrinsics
from services.core.errors import ConfigError
from .cornerdata import crops_view, load_corner_crops
from .corners import INDEX_VIEW, VIEWS, View, probability
from .model import card_probabilities, conv
from .train import _lr_at, for_training, forward, training_precision, update_ema, write_logs, write_metadata

SERIES = (("loss", (200, 0, 0), True), ("accuracy", (0, 160, 0), False), ("confident_wrong", (0, 0, 200), False))
FINETUNE_WARMUP = 20  # steps: a trained classifier needs only a short warm-up
_RANK_OF = np.array([parse_card(n).rank for n in DETECTOR_CLASSES])
_SUIT_OF = np.array([parse_card(n).suit for n in DETECTOR_CLASSES])


@dataclass
class CornerSettings:
    train: list[str]
    val: list[str]  # crop folders, each scored on its own (e.g. one held-out deck a folder)
    out: str
    epochs: int = 12
    batch: int = 128
    lr: float = 2e-3
    width: int = 16
    seed: int = 0
    threads: int = 2
    init: str | None = None  # fine-tune from this classifier (.pt, or .onnx with a .pt beside it)
    member: int = 0  # ... from this net of its view's ensemble
    resume: str | None = None
    minutes: float = 0.0  # wall-time budget of the steps
    zoom: float = 1.1  # crops are scaled by up to this much either way (a deck's index larger or smaller)
    # the share of crops given a highlight as the rack photo's (optics.glare), on the fly (face nets
    # fine-tuned at 0.2 read more first photos and accepted more wrong ones: MODEL_CARD.md, session 23)
    glare: float = 0.0
    precision: str = "auto"  # the forward in bfloat16 or float32 (train.training_precision)
    extra: dict = field(default_factory=dict)


class CornerNet(nn.Module):
    """Six 3x3 conv layers (three of stride 2, the first at once: the crop is at the photo's own,
    soft scale), global average pool, rank and suit logits."""

    def __init__(self, width: int = 16):
        super().__init__()
        w = width
        self.width = width
        self.features = nn.Sequential(conv(3, w, s=2), conv(w, 2 * w), conv(2 * w, 3 * w, s=2), conv(3 * w, 3 * w),
                                      conv(3 * w, 6 * w, s=2), conv(6 * w, 6 * w))
        self.head = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(0.2), nn.Linear(6 * w, 13 + 4))

    def forward(self, x):
        logits = self.head(self.features(x))
        return logits[:, :13], logits[:, 13:]


class _Exported(nn.Module):
    """Each view's nets on its own input. Outputs ``cards``: the normalised product of the card
    probabilities of each view's first net (with several views, each view's rank probabilities
    raised to its ``rank_weight``); with an ensemble, ``cards.more``: the same of the views'
    other nets. Nets of one view trained apart are seldom sure of the same wrong card."""

    def __init__(self, nets: dict[str, list[CornerNet]]):
        super().__init__()
        self.nets = nn.ModuleDict({name: nn.ModuleList(members) for name, members in nets.items()})
        self.rank_weights = [VIEWS[name].rank_weight if len(nets) > 1 else 1.0 for name in nets]

    def _product(self, crops, members: slice) -> torch.Tensor:
        outputs = [(net(x), weight) for nets, x, weight in zip(self.nets.values(), crops, self.rank_weights)
                   for net in nets[members]]
        p = torch.stack([card_probabilities(rank * weight, suit) for (rank, suit), weight in outputs]).prod(0)
        return p / p.sum(1, keepdim=True)

    def forward(self, *crops):
        if max(len(members) for members in self.nets.values()) == 1:
            return self._product(crops, slice(0, 1))
        return self._product(crops, slice(0, 1)), self._product(crops, slice(1, None))


def export_corners(nets: dict[str, list[CornerNet]], path: Path, extra: dict | None = None) -> Path:
    """``path`` (.onnx) reading the crops of each view of ``nets`` (by view name: that view's
    nets, the first of each answering ``cards``, the others ``cards.more``), and the nets' weights
    beside it (.pt) for fine-tuning."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    views = [VIEWS[name] for name in nets]
    exported = _Exported({name: [copy.deepcopy(net).eval() for net in members] for name, members in nets.items()})
    outputs = ["cards", "cards.more"][:1 + (max(len(m) for m in nets.values()) > 1)]
    torch.onnx.export(exported, tuple(torch.zeros(13, 3, v.size_px[1], v.size_px[0]) for v in views), str(path),
                      dynamo=False, opset_version=17, input_names=[v.name for v in views], output_names=outputs,
                      dynamic_axes={**{v.name: {0: "n"} for v in views}, **{o: {0: "n"} for o in outputs}})
    torch.save({"views": {name: [net.state_dict() for net in members] for name, members in nets.items()}, **(extra or {})},
               path.with_suffix(".pt"))
    names = ",".join(v.name for v in views)
    return write_metadata(path, {"task": "card-corners", "names": str({i: n for i, n in enumerate(DETECTOR_CLASSES)}),
                                 "imgsz": str([list(v.size_px[::-1]) for v in views] if len(views) > 1 else
                                              list(views[0].size_px[::-1])), "view": names,
                                 "nets": ",".join(str(len(members)) for members in nets.values()),
                                 "rank_weights": ",".join(f"{w:g}" for w in exported.rank_weights),
                                 "description": f"crops of the views {names} -> 52 card probabilities (DETECTOR_CLASSES "
                                                f"order): cards of each view's first net, cards.more of the others"},
                          extra)


def corner_nets(path: str | Path) -> dict[str, list[dict]]:
    """The weights of each net by view name of a corner classifier (its .pt, or the .onnx with
    its .pt beside)."""
    path = Path(path)
    pt = path.with_suffix(".pt") if path.suffix == ".onnx" else path
    if not pt.exists():
        raise ConfigError(f"{path}: no corner-classifier weights (expected {pt})")
    state = torch.load(pt, map_location="cpu", weights_only=False)
    if "views" not in state:  # written before views were named
        return {INDEX_VIEW.name: [state["ema"] if "ema" in state else state]}
    return {name: members if isinstance(members, list) else [members] for name, members in state["views"].items()}


def net_width(weights: dict) -> int:
    """The width of the CornerNet whose weights these are."""
    return weights["head.3.weight"].shape[1] // 6


def _net(weights: dict) -> CornerNet:
    net = CornerNet(net_width(weights))
    net.load_state_dict(weights)
    return net


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)


def combine_corners(paths, out: str | Path, alone: float | None = None, suit: float | None = None) -> Path:
    """One classifier reading every net of the classifiers at ``paths``: nets of one view become
    an ensemble; a net met twice is refused (it would only double its own certainty). ``alone``:
    how sure it must be to read a card against the detector (metadata ``corner_alone``; the
    reader's ALONE when None); ``suit``: how sure to give the detector's rank another suit (metadata
    ``suit_alone``; none when None)."""
    for value, what in ((alone, "--alone"), (suit, "--suit")):
        if value is not None:
            probability(value, what)
    weights: dict[str, list[dict]] = {}
    for path in paths:
        for name, members in corner_nets(path).items():
            for member in members:
                if any(_same_weights(member, other) for other in weights.get(name, [])):
                    raise ConfigError(f"{path}: a net of the {name} view met twice")
                weights.setdefault(name, []).append(member)
    extra = {"combined": ",".join(map(str, paths)), **({} if alone is None else {"corner_alone": f"{alone:g}"}),
             **({} if suit is None else {"suit_alone": f"{suit:g}"})}
    return export_corners({name: [_net(w) for w in members] for name, members in weights.items()}, Path(out), extra)


# --- data ------------------------------------------------------------------------------------
def photo_frame(view: View) -> tuple[float, float]:
    """The rack photo's (w, h) in pixels of ``view``'s crops: the index view is cut at about the
    photo's own scale, the box view about boxes of the index's size."""
    scale = view.px_per_mm / INDEX_VIEW.px_per_mm if view.size_mm[0] else 1.0
    return Intrinsics().width * scale, Intrinsics().height * scale


def augment(crops: np.ndarray, rng: np.random.Generator, zoom: float = 1.1, glare: float = 0.0,
            frame: tuple[float, float] | None = None) -> torch.Tensor:
    """A batch of uint8 BGR crops as RGB tensors in [0, 1], each shifted, scaled (by up to
    ``zoom`` either way), a ``glare`` share of them under a highlight sized to the photo ``frame``
    (a glossy card under a lamp: the twin's photos show it, its crops seldom), lit and noised."""
    h, w = crops.shape[1:3]
    out = np.empty((len(crops), h, w, 3), np.float32)
    for k, crop in enumerate(crops):
        scale = np.exp(rng.uniform(-np.log(zoom), np.log(zoom)))
        matrix = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-3, 3), scale)
        matrix[:, 2] += rng.uniform(-3, 3, 2)
        img = cv2.warpAffine(crop, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if rng.random() < 0.3:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
        if glare and rng.random() < glare:
            img = optics.glare(rng, img, frame)
        x = img.astype(np.float32) / 255.0
        x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean() * rng.uniform(0.7, 1.3)  # contrast, brightness
        x *= rng.uniform(0.9, 1.1, 3)  # white balance
        out[k] = x + rng.normal(0, rng.uniform(0, 0.04), x.shape)
    return torch.from_numpy(np.ascontiguousarray(out[..., ::-1].clip(0, 1).transpose(0, 3, 1, 2)))


def as_input(crops: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(crops[..., ::-1].transpose(0, 3, 1, 2))).float() / 255.0


def predict(net: nn.Module, crops: np.ndarray, batch: int = 512) -> np.ndarray:
    """[N, 52] card probabilities."""
    net.eval()
    with torch.no_grad():
        return torch.cat([card_probabilities(*net(as_input(crops[i:i + batch])))
                          for i in range(0, len(crops), batch)]).numpy()


def score(net: nn.Module, crops: np.ndarray, classes: np.ndarray, sure: float = 0.5) -> dict:
    """Accuracy, and the share of crops read wrongly at least ``sure`` probable."""
    probs = predict(net, crops)
    best = probs.argmax(1)
    wrong = best != classes
    return {"accuracy": round(float(1 - wrong.mean()), 4),
            "confident_wrong": round(float((wrong & (probs.max(1) >= sure)).mean()), 4)}


# --- the loop --------------------------------------------------------------------------------
def train_corners(s: CornerSettings, log=print) -> dict:
    if not 0 <= s.glare <= 1:
        raise ConfigError(f"--glare {s.glare}: the share of crops given a highlight is from 0 to 1")
    bf16 = training_precision(s.precision) == "bf16"
    torch.manual_seed(s.seed)
    torch.set_num_threads(s.threads)
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    view = crops_view([*s.train, *s.val])
    crops, classes, _ = load_corner_crops(s.train)
    vals = {Path(v).name: load_corner_crops([v])[:2] for v in s.val}
    net = CornerNet(s.width)
    if s.init:
        members = corner_nets(s.init).get(view.name, [])
        if len(members) <= s.member:
            raise ConfigError(f"{s.init}: no net {s.member} of the {view.name} view the crops show "
                              f"({len(members)} of that view)")
        if net_width(members[s.member]) != s.width:
            raise ConfigError(f"{s.init}: a classifier of another width than --width {s.width}")
        net.load_state_dict(members[s.member])
    net = for_training(net, bf16)
    ema = copy.deepcopy(net).eval()
    opt = torch.optim.AdamW(net.parameters(), lr=s.lr, weight_decay=5e-4)
    steps = max(1, len(crops) // s.batch)
    history, first, elapsed = [], 0, 0.0
    if s.resume:
        state = torch.load(s.resume, map_location="cpu", weights_only=False)
        net.load_state_dict(state["model"]), ema.load_state_dict(state["ema"]), opt.load_state_dict(state["optimizer"])
        history, first, elapsed = state["history"], state["epoch"], state["elapsed_s"]
    log(f"training the corner classifier on {len(crops)} crops of the {view.name} view, {sum(p.numel() for p in net.parameters()) / 1e6:.2f} M "
        f"parameters, {s.epochs} epochs x {steps} steps" + (f", resuming after epoch {first}" if s.resume else ""))
    started, budget_s, step = time.time() - elapsed, s.minutes * 60, first * steps
    total = steps * s.epochs
    labels = torch.from_numpy(np.stack([_RANK_OF[classes], _SUIT_OF[classes]], 1))
    frame = photo_frame(view)
    for epoch in range(first, s.epochs):
        rng = np.random.default_rng([s.seed, epoch])
        order = rng.permutation(len(crops))
        net.train()
        loss_sum, i = 0.0, 0
        for i in range(steps):
            if budget_s and time.time() - started >= budget_s:
                break
            idx = order[i * s.batch:(i + 1) * s.batch]
            progress = max(step / total, (time.time() - started) / budget_s if budget_s else 0.0)
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, progress, s.lr, warmup=FINETUNE_WARMUP if s.init else min(200, total // 10))
            rank, suit = forward(net, augment(crops[idx], rng, s.zoom, s.glare, frame), bf16)
            y = labels[idx]
            loss = F.cross_entropy(rank, y[:, 0], label_smoothing=0.05) + F.cross_entropy(suit, y[:, 1], label_smoothing=0.05)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            update_ema(ema, net, step)
            loss_sum += loss.item()
            print(f"\rcorners epoch {epoch + 1}/{s.epochs} step {i + 1}/{steps} loss {loss_sum / (i + 1):.3f}",
                  end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        record = {"epoch": epoch + 1, "loss": round(loss_sum / max(1, i + 1), 4), "steps": step,
                  "elapsed_s": round(time.time() - started, 1)}
        scores = {name: score(ema, *data) for name, data in vals.items()}
        if scores:
            record.update(accuracy=min(v["accuracy"] for v in scores.values()),
                          confident_wrong=max(v["confident_wrong"] for v in scores.values()), val=scores)
        history.append(record)
        torch.save({"ema": ema.state_dict(), "model": net.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                    "history": history, "elapsed_s": time.time() - started, "settings": {**asdict(s), "resume": None}},
                   out / "last.pt")
        write_logs(out, history, SERIES, "worst accuracy, confident wrong")
        log(json.dumps(record))
        if budget_s and time.time() - started >= budget_s:
            break
    wall_s = round(time.time() - started, 1)
    onnx_path = export_corners({view.name: [ema]}, out / "cards-corners.onnx", {"train_wall_s": wall_s, "epochs": len(history),
                                                                            **s.extra})
    return {"onnx": str(onnx_path), "history": history, "train_wall_s": wall_s}


def resume_corner_settings(checkpoint: str | Path) -> CornerSettings:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if "settings" not in state:
        raise ConfigError(f"{checkpoint}: not a resumable corner-classifier checkpoint")
    return CornerSettings(**{**state["settings"], "resume": str(checkpoint)})
