"""Hand values for 5-card hands and 3-card fronts on one scale, so "front <= middle" is a single
comparison. Higher is better. Order is the standard poker order: category, then ranks; suits
never break ties; A-2-3-4-5 is the lowest straight. A 3-card front is valued as a 5-card hand of
the same category whose missing kickers are lower than any card.

value = category * 14**5 + the five significant ranks (rank + 1, 0 for missing) in base 14.
Batch form: ``evaluate5`` / ``evaluate3`` over numpy arrays of card indices (rank * 4 + suit),
through a card-by-card state table (one gather per card).
"""
from __future__ import annotations

from collections import Counter
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

HIGH_CARD, PAIR, TWO_PAIR, TRIPS, STRAIGHT, FLUSH, FULL_HOUSE, QUADS, STRAIGHT_FLUSH = range(9)
CATEGORY_NAMES = ("high card", "pair", "two pair", "three of a kind", "straight", "flush", "full house",
                  "four of a kind", "straight flush")
BASE = 14
CATEGORY_SCALE = BASE ** 5


def _encode(category: int, ranks: list[int]) -> int:
    digits = [r + 1 for r in ranks] + [0] * (5 - len(ranks))
    value = category
    for d in digits:
        value = value * BASE + d
    return value


def category_of(value) -> np.ndarray | int:
    return value // CATEGORY_SCALE


def value_of_ranks(ranks: tuple[int, ...], flush: bool) -> int:
    """The value of a hand from its ranks (0 = two .. 12 = ace) and whether it is a flush."""
    counts = Counter(ranks)
    # significant order: by count, then by rank, both descending
    groups = sorted(counts.items(), key=lambda rc: (rc[1], rc[0]), reverse=True)
    ordered = [r for r, c in groups for _ in range(c)]
    shape = sorted(counts.values(), reverse=True)
    if len(ranks) == 3:
        category = {(3,): TRIPS, (2, 1): PAIR}.get(tuple(shape), HIGH_CARD)
        return _encode(category, ordered)
    distinct = sorted(counts, reverse=True)
    straight_high = None
    if len(distinct) == 5:
        if distinct[0] - distinct[4] == 4:
            straight_high = distinct[0]
        elif distinct == [12, 3, 2, 1, 0]:  # the wheel: five-high
            straight_high = 3
    if straight_high is not None:
        return _encode(STRAIGHT_FLUSH if flush else STRAIGHT, [straight_high])
    if flush:
        return _encode(FLUSH, ordered)
    category = {(4, 1): QUADS, (3, 2): FULL_HOUSE, (3, 1, 1): TRIPS, (2, 2, 1): TWO_PAIR,
                (2, 1, 1, 1): PAIR}.get(tuple(shape), HIGH_CARD)
    return _encode(category, ordered)


@lru_cache(maxsize=None)
def state_table(size: int) -> np.ndarray:
    """The state table for ``size`` cards, built once and then kept in the user's cache folder."""
    path = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "poker-robot" / f"states{size}-v1.npy"
    try:
        return np.load(path)
    except (OSError, ValueError):
        table = build_state_table(size)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, table)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home only costs the build next time
    return table


def build_state_table(size: int) -> np.ndarray:
    """A card-by-card state machine for hands of ``size`` cards, flattened for numpy gathers.

    A state is (sorted ranks so far, the common suit or 4 when mixed); ``table[state * 52 + card]``
    is the next state times 52, and after the last card it is the hand's value. Evaluating a batch
    is then ``size`` gathers, whatever the order of the cards.
    """
    ids: dict[tuple, int] = {((), -1): 0}
    layers = [[((), -1)]]
    rows: dict[int, list[int]] = {}
    for depth in range(size):
        nxt: list[tuple] = []
        for state in layers[-1]:
            ranks, suit = state
            row = []
            for card in range(52):
                rank, card_suit = card >> 2, card & 3
                new_ranks = tuple(sorted(ranks + (rank,)))
                new_suit = card_suit if suit in (-1, card_suit) else 4
                if new_ranks.count(rank) > 4:
                    row.append(0)  # impossible with distinct cards
                elif depth == size - 1:
                    row.append(value_of_ranks(new_ranks, size == 5 and new_suit != 4))
                else:
                    key = (new_ranks, new_suit)
                    if key not in ids:
                        ids[key] = len(ids)
                        nxt.append(key)
                    row.append(ids[key] * 52)
            rows[ids[state]] = row
        layers.append(nxt)
    table = np.zeros(len(rows) * 52, np.int32)
    for state_id, row in rows.items():
        table[state_id * 52:(state_id + 1) * 52] = row
    return table


def _walk(table: np.ndarray, cards: np.ndarray) -> np.ndarray:
    cards = np.asarray(cards, dtype=np.intp)
    state = table[cards[..., 0]]
    for i in range(1, cards.shape[-1]):
        state = table[state + cards[..., i]]
    return state


def evaluate5(cards: np.ndarray) -> np.ndarray:
    """Values of 5-card hands: ``cards`` is [..., 5] card indices; returns [...] int32."""
    return _walk(state_table(5), cards)


def evaluate3(cards: np.ndarray) -> np.ndarray:
    """Values of 3-card fronts: ``cards`` is [..., 3] card indices; returns [...] int32."""
    return _walk(state_table(3), cards)


@lru_cache(maxsize=None)
def _state_list(size: int) -> list[int]:
    return state_table(size).tolist()  # plain ints: one hand at a time without numpy overhead


def evaluate(cards) -> int:
    """The value of one hand of 3 or 5 cards (``Card`` objects or indices)."""
    if len(cards) not in (3, 5):
        raise ValueError(f"a hand has 3 or 5 cards, got {len(cards)}")
    table = _state_list(len(cards))
    state = 0
    for c in cards:
        state = table[state + (c if isinstance(c, (int, np.integer)) else c.index)]
    return state


def describe(value: int) -> str:
    return CATEGORY_NAMES[int(category_of(value))]
