"""The big pips as a witness of each slot's suit (``cards-pips.onnx``: the ``pips`` view, the card's
upper half without its index column).

Glare or a dark, blurred photo can leave an index's small suit sign reading as the other suit of
its colour to every index net at once, and surely (a warwick 2C read as 2S, the corner check at
1.00). The pips beside it are many times larger; a net that never sees the index reads them on
their own. It only objects: a read whose suit the pips surely contradict is refused, so the
conductor takes another photo (MODEL_CARD.md, session 38).

They witness a rank too, where nothing else does: where the detector found no index and a lamp's
highlight washed out the rank of the index the classifier read alone, the index nets can be sure of
a rank they cannot see (a nicu 9C read as 5C at 0.96), so such a card is refused unless its pips
read its rank (MODEL_CARD.md, session 39).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from services.core.cards import DETECTOR_CLASSES, RANKS, SUITS
from services.core.cell import Geometry
from services.core.config import Intrinsics
from services.core.errors import ConfigError
from .corners import INDEX_VIEW, VIEWS, CornerClassifier, RackCorners
from .faces import paper_level, paper_levels, washed

PIPS_VIEW = VIEWS["pips"]
SHIPPED_PIPS = Path(__file__).with_name("weights") / "cards-pips.onnx"
_SUIT_OF = np.array([SUITS.index(name[-1]) for name in DETECTOR_CLASSES])
_RANK_OF = np.array([RANKS.index(name[:-1]) for name in DETECTOR_CLASSES])
# a court's pips are its picture and an ace's one pip is often the deck's ornament (penguins' aces):
# on 2,197 right reads of held-out decks, 3.1 % of aces' pips read another suit at 0.5 or more, 0.05 %
# of the number cards' (MODEL_CARD.md, session 38), so only the number cards are witnessed
WITNESSED = np.array([name[:-1] not in ("J", "Q", "K", "A") for name in DETECTOR_CLASSES])


def pips_path(spec: str) -> Path:
    """A pips classifier from a path, or the shipped one's name (``cards-pips``)."""
    return SHIPPED_PIPS if spec in ("", SHIPPED_PIPS.stem) else Path(spec)


def suit_probabilities(cards: np.ndarray) -> np.ndarray:
    """[N, 4] (SUITS order): the suit marginals of [N, 52] card probabilities."""
    return _marginals(cards, _SUIT_OF, len(SUITS))


def rank_probabilities(cards: np.ndarray) -> np.ndarray:
    """[N, 13] (RANKS order): the rank marginals of [N, 52] card probabilities."""
    return _marginals(cards, _RANK_OF, len(RANKS))


def _marginals(cards: np.ndarray, of: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((len(cards), n))
    np.add.at(out.T, of, cards.T)
    return out / np.maximum(out.sum(1, keepdims=True), np.finfo(np.float64).tiny)


class PipsReader:
    """Each rack slot's suit read from its pips: the crops placed as the corner classifier's are
    (the same registration offset), read by a classifier of the ``pips`` view."""

    def __init__(self, classifier: CornerClassifier, geometry: Geometry, intrinsics: Intrinsics):
        if [v.name for v in classifier.views] != [PIPS_VIEW.name]:
            raise ConfigError(f"{classifier.path}: not a pips classifier (it reads the view "
                              f"{', '.join(v.name for v in classifier.views)}, not {PIPS_VIEW.name})")
        self.classifier, self.corners = classifier, RackCorners(geometry, intrinsics, PIPS_VIEW)
        self.index = RackCorners(geometry, intrinsics, INDEX_VIEW)
        self.index_pixels = geometry.slot_index_pixels(intrinsics)

    def cards(self, photo: np.ndarray, offset_px, slots=range(13)) -> np.ndarray:
        """[len(slots), 52]: each card's probability from each slot's pips."""
        return self.classifier.probabilities(self.corners.crops(photo, offset_px, slots))

    def objection(self, photo: np.ndarray, offset_px, cards: np.ndarray, sure: float,
                  alone: np.ndarray | None = None, washed_share: float = 1.0, rank_sure: float = 0.0) -> str | None:
        """:func:`pips_objection` to the read ``cards``, then :func:`rank_objection` to its slots
        read ``alone`` (a mask; none: no slot) whose rank is washed out (:meth:`washed_ranks` at
        least ``washed_share``); only those slots' and the number cards' pips read."""
        doubted = np.zeros(len(cards), bool)
        if alone is not None and alone.any():
            doubted = alone & (self.washed_ranks(photo, offset_px) >= washed_share)
        probs = np.zeros((len(cards), len(DETECTOR_CLASSES)))
        slots = np.flatnonzero(WITNESSED[cards] | doubted)
        if len(slots):
            probs[slots] = self.cards(photo, offset_px, slots)
        return (pips_objection(cards, suit_probabilities(probs), sure)
                or rank_objection(cards, rank_probabilities(probs), doubted, rank_sure))

    def washed_ranks(self, photo: np.ndarray, offset_px) -> np.ndarray:
        """[13]: the share of each slot's rank (its index crop's upper half) that a lamp's highlight
        washed out (:func:`.faces.washed`, each slot's paper from the plane over the 13 slots')."""
        crops = self.index.crops(photo, offset_px)
        papers = paper_levels(np.array([paper_level(crop) for crop in crops]), self.index_pixels)
        return np.array([washed(crop[:len(crop) // 2], paper).mean() for crop, paper in zip(crops, papers)])


def pips_objection(cards: np.ndarray, suits: np.ndarray, sure: float) -> str | None:
    """What is wrong with a read (``cards``, DETECTOR_CLASSES index by slot) whose number card's
    suit the pips (``suits``, [13, 4] by slot, :meth:`PipsReader.suits`; the other slots' rows
    unused) read as another one at least ``sure``; None: nothing."""
    for slot in np.flatnonzero(WITNESSED[cards]):
        best = int(suits[slot].argmax())
        if best != _SUIT_OF[cards[slot]] and suits[slot, best] >= sure:
            return (f"slot {slot}: read {DETECTOR_CLASSES[cards[slot]]}, but its pips read as "
                    f"{SUITS[best]} ({suits[slot, best]:.2f} >= {sure:.2f})")
    return None


def rank_objection(cards: np.ndarray, ranks: np.ndarray, doubted: np.ndarray, sure: float) -> str | None:
    """What is wrong with a read (``cards`` by slot) whose ``doubted`` slot (read by the classifier
    alone, its rank washed out) is a number card whose pips (``ranks``, [13, 13] by slot:
    :func:`rank_probabilities`) give its rank less than ``sure``, or a court or an ace, whose pips
    cannot witness it; None: nothing."""
    for slot in np.flatnonzero(doubted):
        card = DETECTOR_CLASSES[cards[slot]]
        read = f"slot {slot}: read {card} with its rank washed out and no index found, and"
        if not WITNESSED[cards[slot]]:
            return f"{read} a court's or an ace's pips do not show its rank"
        p = ranks[slot, _RANK_OF[cards[slot]]]
        if p < sure:
            return f"{read} its pips do not read a {card[:-1]} ({p:.2f} < {sure:.2f})"
    return None
