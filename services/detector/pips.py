"""The big pips as a witness of each slot's suit (``cards-pips.onnx``: the ``pips`` view, the card's
upper half without its index column).

Glare or a dark, blurred photo can leave an index's small suit sign reading as the other suit of
its colour to every index net at once, and surely (a warwick 2C read as 2S, the corner check at
1.00). The pips beside it are many times larger; a net that never sees the index reads them on
their own. It only objects: a read whose suit the pips surely contradict is refused, so the
conductor takes another photo (MODEL_CARD.md, session 38).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from services.core.cards import DETECTOR_CLASSES, SUITS
from services.core.cell import Geometry
from services.core.config import Intrinsics
from services.core.errors import ConfigError
from .corners import VIEWS, CornerClassifier, RackCorners

PIPS_VIEW = VIEWS["pips"]
SHIPPED_PIPS = Path(__file__).with_name("weights") / "cards-pips.onnx"
_SUIT_OF = np.array([SUITS.index(name[-1]) for name in DETECTOR_CLASSES])
# a court's pips are its picture and an ace's one pip is often the deck's ornament (penguins' aces):
# on 2,197 right reads of held-out decks, 3.1 % of aces' pips read another suit at 0.5 or more, 0.05 %
# of the number cards' (MODEL_CARD.md, session 38), so only the number cards are witnessed
WITNESSED = np.array([name[:-1] not in ("J", "Q", "K", "A") for name in DETECTOR_CLASSES])


def pips_path(spec: str) -> Path:
    """A pips classifier from a path, or the shipped one's name (``cards-pips``)."""
    return SHIPPED_PIPS if spec in ("", SHIPPED_PIPS.stem) else Path(spec)


def suit_probabilities(cards: np.ndarray) -> np.ndarray:
    """[N, 4] (SUITS order): the suit marginals of [N, 52] card probabilities."""
    out = np.zeros((len(cards), len(SUITS)))
    np.add.at(out.T, _SUIT_OF, cards.T)
    return out / np.maximum(out.sum(1, keepdims=True), np.finfo(np.float64).tiny)


class PipsReader:
    """Each rack slot's suit read from its pips: the crops placed as the corner classifier's are
    (the same registration offset), read by a classifier of the ``pips`` view."""

    def __init__(self, classifier: CornerClassifier, geometry: Geometry, intrinsics: Intrinsics):
        if [v.name for v in classifier.views] != [PIPS_VIEW.name]:
            raise ConfigError(f"{classifier.path}: not a pips classifier (it reads the view "
                              f"{', '.join(v.name for v in classifier.views)}, not {PIPS_VIEW.name})")
        self.classifier, self.corners = classifier, RackCorners(geometry, intrinsics, PIPS_VIEW)

    def suits(self, photo: np.ndarray, offset_px, slots=range(13)) -> np.ndarray:
        """[len(slots), 4]: each suit's probability from each slot's pips."""
        return suit_probabilities(self.classifier.probabilities(self.corners.crops(photo, offset_px, slots)))

    def objection(self, photo: np.ndarray, offset_px, cards: np.ndarray, sure: float) -> str | None:
        """:func:`pips_objection` to the read ``cards``, only its number cards' pips read."""
        suits = np.zeros((len(cards), len(SUITS)))
        slots = np.flatnonzero(WITNESSED[cards])
        if len(slots):
            suits[slots] = self.suits(photo, offset_px, slots)
        return pips_objection(cards, suits, sure)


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
