"""The project's own small card-corner detector (torch; used for training and export only).

Anchor-free, two levels (strides 8 and 16), decoupled heads; exported with the decode inside
the graph in the YOLOv8 layout ``[1, 4 + nc, N]`` (cx, cy, w, h in input pixels, class
scores after sigmoid), so one decoder serves this model and users' Ultralytics exports.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

STRIDES = (8, 16)


def conv(c_in: int, c_out: int, k: int = 3, s: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, s, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(c_out), nn.SiLU())


def separable(c_in: int, c_out: int, s: int = 1) -> nn.Sequential:
    """Depthwise 3x3 then pointwise 1x1: most of the accuracy of a 3x3 conv at a tenth of its cost."""
    return nn.Sequential(conv(c_in, c_in, 3, s, groups=c_in), conv(c_in, c_out, 1))


class Residual(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.body = separable(c, c)

    def forward(self, x):
        return x + self.body(x)


RANKS, SUITS = 13, 4
CLS_CHANNELS = 1 + RANKS + SUITS  # objectness, rank logits, suit logits


class Head(nn.Module):
    """Per cell: box distances, and a card as objectness x P(rank) x P(suit) -- factorised, so
    the rank glyphs and the suit glyphs are each learnt from every card that shows them."""

    def __init__(self, c: int):
        super().__init__()
        self.cls = nn.Sequential(separable(c, c), separable(c, c), nn.Conv2d(c, CLS_CHANNELS, 1))
        self.reg = nn.Sequential(separable(c, c), separable(c, c), nn.Conv2d(c, 4, 1))
        with torch.no_grad():
            self.cls[-1].bias.zero_()
            self.cls[-1].bias[0] = -4.6  # objectness prior 1 % so early losses stay sane

    def forward(self, x):
        return self.reg(x), self.cls(x)


class CornerNet(nn.Module):
    """Outputs raw per-level (ltrb, logits) maps; ``decode`` turns them into boxes."""

    def __init__(self, nc: int = 52, width: int = 64):
        super().__init__()
        w = width
        self.nc, self.width = nc, width
        # space-to-depth first: no full-resolution activations, which dominate CPU training time
        self.stem = nn.Sequential(nn.PixelUnshuffle(4), conv(48, 32, 3), Residual(32))
        self.p3 = nn.Sequential(conv(32, w, 3, 2), Residual(w), Residual(w), Residual(w))
        self.p4 = nn.Sequential(conv(w, 2 * w, 3, 2), Residual(2 * w), Residual(2 * w), Residual(2 * w))
        self.lat4 = conv(2 * w, w, 1)
        self.fuse3 = conv(2 * w, w, 1)
        self.heads = nn.ModuleList([Head(w), Head(w)])

    def forward(self, x):
        c3 = self.p3(self.stem(x))
        f4 = self.lat4(self.p4(c3))
        f3 = self.fuse3(torch.cat([c3, F.interpolate(f4, scale_factor=2.0, mode="nearest")], 1))
        return [head(f) for head, f in zip(self.heads, (f3, f4))]


def width_of(weights: dict) -> int:
    """The ``width`` a CornerNet state dict was built with."""
    return int(weights["p3.0.0.weight"].shape[0])


@torch.no_grad()
def widen(net: CornerNet, width: int) -> CornerNet:
    """A wider CornerNet that computes exactly what ``net`` computes, to train on from there.

    Each layer keeps its old channels; the new ones start from fresh weights, and the weights by
    which an old channel would read a new one start at zero, so the outputs are unchanged until
    training puts the new channels to use."""
    if width < net.width:
        raise ValueError(f"cannot narrow a width-{net.width} detector to {width}")
    wide = CornerNet(net.nc, width)
    new_state = wide.state_dict()
    for name, old in net.state_dict().items():
        new = new_state[name]
        if old.shape == new.shape:
            new.copy_(old)
            continue
        rows = slice(0, old.shape[0])
        if old.dim() == 1:
            new[rows] = old
            continue
        inputs = torch.arange(old.shape[1])
        if name.startswith("fuse3."):  # its input is cat([p3, upsampled p4]): the second half moves
            half = net.width
            inputs = torch.cat([inputs[:half], inputs[half:] - half + width])
        if old.shape[1] > 1:  # not depthwise: old outputs read no new input channel
            new[rows] = 0
        new[rows, inputs] = old
    wide.load_state_dict(new_state)
    return wide


def grid_points(h: int, w: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres [N, 2] and their strides [N] for an input of h x w, levels in order."""
    points, strides = [], []
    for s in STRIDES:
        ys, xs = torch.meshgrid(torch.arange(h // s, device=device), torch.arange(w // s, device=device), indexing="ij")
        points.append(torch.stack([xs, ys], -1).reshape(-1, 2).float().add(0.5).mul(s))
        strides.append(torch.full((points[-1].shape[0],), float(s), device=device))
    return torch.cat(points), torch.cat(strides)


def flatten(outputs) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-level maps to ltrb distances [B, N, 4] (in strides) and logits [B, N, CLS_CHANNELS]."""
    ltrb = torch.cat([r.flatten(2) for r, _ in outputs], 2).transpose(1, 2)
    logits = torch.cat([c.flatten(2) for _, c in outputs], 2).transpose(1, 2)
    return ltrb, logits


def ltrb_to_boxes(ltrb: torch.Tensor, points: torch.Tensor, strides: torch.Tensor) -> torch.Tensor:
    d = F.softplus(ltrb) * strides[None, :, None]
    return torch.cat([points[None] - d[..., :2], points[None] + d[..., 2:]], -1)


def card_probabilities(rank_logits: torch.Tensor, suit_logits: torch.Tensor) -> torch.Tensor:
    """[..., 52] P(rank) x P(suit) in the detector's class order (DETECTOR_CLASSES)."""
    rank, suit = rank_logits.softmax(-1), suit_logits.softmax(-1)
    by_index = (rank.unsqueeze(-1) * suit.unsqueeze(-2)).flatten(-2)  # rank-major: Card.index order
    return by_index.index_select(-1, _CLASS_TO_INDEX)


def class_scores(logits: torch.Tensor) -> torch.Tensor:
    """[B, N, 52] scores in the detector's class order (DETECTOR_CLASSES) from factorised logits."""
    return logits[..., :1].sigmoid() * card_probabilities(logits[..., 1:1 + RANKS], logits[..., 1 + RANKS:])


def _class_to_index() -> torch.Tensor:
    from services.core.cards import DETECTOR_CLASSES, parse_card

    return torch.tensor([parse_card(name).index for name in DETECTOR_CLASSES], dtype=torch.long)


_CLASS_TO_INDEX = _class_to_index()


class Exported(nn.Module):
    """The network with its decode, for a fixed input size: [1, 4 + nc, N] (YOLOv8 layout)."""

    def __init__(self, net: CornerNet, h: int, w: int):
        super().__init__()
        self.net = net
        points, strides = grid_points(h, w)
        self.register_buffer("points", points)
        self.register_buffer("strides", strides)

    def forward(self, x):
        ltrb, logits = flatten(self.net(x))
        boxes = ltrb_to_boxes(ltrb, self.points, self.strides)
        cxcywh = torch.cat([(boxes[..., :2] + boxes[..., 2:]) / 2, boxes[..., 2:] - boxes[..., :2]], -1)
        return torch.cat([cxcywh, class_scores(logits)], -1).transpose(1, 2)
