"""Playing cards as the project writes them: rank then suit, ``AS``, ``10H``, ``QD``.

On input ``T`` stands for ten and lower case is accepted; output is always canonical.
The detector's 52 classes follow the Roboflow playing-cards dataset: names sorted as strings.
"""
from __future__ import annotations

from typing import Iterable, NamedTuple

from .errors import CardError

RANKS = ("2", "3", "4", "5", "6", "7", "8", "9", "10", "J", "Q", "K", "A")
SUITS = ("C", "D", "H", "S")


class Card(NamedTuple):
    """A card. ``rank`` is 0 (two) .. 12 (ace); ``suit`` indexes ``SUITS``. A named tuple, so
    comparing and sorting cards (rank, then suit) runs at C speed in the splitters."""

    rank: int
    suit: int

    @property
    def index(self) -> int:
        """0..51, rank-major (2C=0, 2D=1, ..., AS=51)."""
        return self.rank * 4 + self.suit

    @classmethod
    def from_index(cls, index: int) -> "Card":
        if not 0 <= index < 52:
            raise CardError(f"card index {index} is outside 0..51")
        return cls(index // 4, index % 4)

    @property
    def rank_text(self) -> str:
        return RANKS[self.rank]

    def __str__(self) -> str:
        return RANKS[self.rank] + SUITS[self.suit]

    def __repr__(self) -> str:
        return f"Card({self})"


def parse_card(text: str) -> Card:
    """Parse ``AS``, ``10h``, ``Td``...; raise CardError naming the text otherwise."""
    if not isinstance(text, str):
        raise CardError(f"card {text!r} is not a string")
    s = text.strip().upper()
    if len(s) < 2:
        raise CardError(f"card {text!r} is not a card (expected rank then suit, e.g. AS, 10H)")
    rank, suit = s[:-1], s[-1]
    if rank == "T":
        rank = "10"
    if rank not in RANKS:
        raise CardError(f"card {text!r} has an invalid rank {rank!r} (expected one of {' '.join(RANKS)})")
    if suit not in SUITS:
        raise CardError(f"card {text!r} has an invalid suit {suit!r} (expected one of C D H S)")
    return Card(RANKS.index(rank), SUITS.index(suit))


def parse_cards(texts: Iterable[str], count: int | None = None) -> list[Card]:
    """Parse several cards, refusing duplicates and (when given) a wrong count."""
    texts = list(texts)
    if count is not None and len(texts) != count:
        raise CardError(f"expected {count} cards, got {len(texts)}")
    cards: list[Card] = []
    for text in texts:
        card = parse_card(text)
        if card in cards:
            raise CardError(f"card {card} is given twice")
        cards.append(card)
    return cards


def full_deck() -> list[Card]:
    return [Card.from_index(i) for i in range(52)]


# The Roboflow playing-cards class order: the 52 names sorted as strings.
DETECTOR_CLASSES: tuple[str, ...] = tuple(sorted(str(c) for c in full_deck()))


def class_index(card: Card) -> int:
    return DETECTOR_CLASSES.index(str(card))


def card_from_class_name(name: str) -> Card:
    """Map a dataset class name (any case, ``10`` or ``T``) to a card."""
    return parse_card(name)
