"""The paper's divide-hands algorithm: a greedy search from straight flush down to high card.
The first two hands found go to the back, then the middle; the last three cards form the front.

Its considerations, as the paper lists them:
- kickers of the first hand are the smallest cards that break nothing the next hand needs
  (a straight, four kings and two pairs: the smaller pair gives the quads its fifth card);
- a flush takes the suit's largest card and four more of that suit from small to large;
- two pair is made of the largest and the smallest pair, so the front stays high;
- trips take the two smallest cards; a high-card hand is the largest card and the four smallest;
- a full house takes the smallest pair, never a card of another three of a kind;
- kickers of the second hand leave the strongest possible front.
"""
from __future__ import annotations

from collections import defaultdict
from itertools import combinations

from services.core.cards import Card
from .evaluator import evaluate

Hand = list[Card]


def _by_rank(cards: list[Card]) -> dict[int, list[Card]]:
    groups: dict[int, list[Card]] = defaultdict(list)
    for c in sorted(cards, reverse=True):
        groups[c.rank].append(c)
    return groups


def _straight_ranks(ranks: set[int]) -> list[list[int]]:
    """Every straight present, highest first, as its five ranks (the wheel last)."""
    runs = [[top - i for i in range(5)] for top in range(12, 3, -1) if all(top - i in ranks for i in range(5))]
    if {12, 0, 1, 2, 3} <= ranks:
        runs.append([3, 2, 1, 0, 12])
    return runs


def _straight_flushes(cards: list[Card]) -> list[Hand]:
    found = []
    for suit in range(4):
        suited = {c.rank: c for c in cards if c.suit == suit}
        found += [[suited[r] for r in run] for run in _straight_ranks(set(suited))]
    return sorted(found, key=evaluate, reverse=True)


def _flush_structures(cards: list[Card]) -> list[Hand]:
    """Flushes as the paper makes them: the suit's largest card and its four smallest."""
    found = []
    for suit in range(4):
        suited = sorted((c for c in cards if c.suit == suit), reverse=True)
        if len(suited) >= 5:
            found.append([suited[0]] + sorted(suited[1:])[:4])
    return sorted(found, key=evaluate, reverse=True)


def _straights(cards: list[Card]) -> list[Hand]:
    groups = _by_rank(cards)
    # prefer cards whose rank has a single card, so pairs stay whole
    pick = lambda r: min(groups[r], key=lambda c: (len(groups[r]) > 1, c.suit))  # noqa: E731
    return [[pick(r) for r in run] for run in _straight_ranks(set(groups))]


def _protected(cards: list[Card]) -> set[Card]:
    """Cards the next hand of the search would use: those of a straight flush, flush or straight."""
    for finder in (_straight_flushes, _flush_structures, _straights):
        hands = finder(cards)
        if hands:
            return set(hands[0])
    return set()


def _fillers(rest: list[Card], n: int, first_hand: bool) -> list[Card] | None:
    """The ``n`` kickers for a hand from ``rest``.

    For the first hand: the smallest single cards not protected for the next hand, then the
    cards of the smallest pairs. For the second hand: those that leave the strongest front.
    """
    if len(rest) < n:
        return None
    if not first_hand:
        best = max(combinations(sorted(rest), len(rest) - n), key=lambda front: (evaluate(front) if len(front) == 3 else 0))
        return [c for c in rest if c not in best]
    protected = _protected(rest)
    groups = _by_rank([c for c in rest if c not in protected])
    ordered = sorted(groups.values(), key=lambda g: (len(g), g[0].rank))  # singles first, small first
    pool = [c for g in ordered for c in sorted(g)]
    pool += sorted(protected)  # only when nothing else is left
    return pool[:n]


def _of_a_kind(cards: list[Card], size: int) -> list[Hand]:
    return [g[:size] for r, g in sorted(_by_rank(cards).items(), reverse=True) if len(g) >= size]


def _find(category: str, cards: list[Card], first_hand: bool) -> Hand | None:
    """The largest hand of ``category`` in ``cards``, with its kickers, or None."""
    groups = _by_rank(cards)
    if category == "straight flush":
        hands = _straight_flushes(cards)
        return hands[0] if hands else None
    if category == "flush":
        hands = _flush_structures(cards)
        return hands[0] if hands else None
    if category == "straight":
        hands = _straights(cards)
        return hands[0] if hands else None
    if category == "full house":
        trips = _of_a_kind(cards, 3)
        if not trips:
            return None
        top = trips[0]
        pairs = [g[:2] for r, g in sorted(groups.items()) if len(g) == 2]  # smallest true pair first
        broken = [g[:2] for r, g in sorted(groups.items()) if len(g) >= 3 and r != top[0].rank]
        pair = (pairs or broken or [None])[0]
        return top + pair if pair else None
    size = {"four of a kind": 4, "three of a kind": 3, "pair": 2}.get(category)
    if size:
        made = _of_a_kind(cards, size)
        if not made:
            return None
        core = made[0]
        fill = _fillers([c for c in cards if c not in core], 5 - size, first_hand)
        return core + fill if fill is not None else None
    if category == "two pair":
        pairs = [g[:2] for r, g in sorted(groups.items(), reverse=True) if len(g) >= 2]
        if len(pairs) < 2:
            return None
        core = pairs[0] + pairs[-1]  # the largest and the smallest pair
        fill = _fillers([c for c in cards if c not in core], 1, first_hand)
        return core + fill if fill is not None else None
    raise ValueError(category)


SEARCH_ORDER = ("straight flush", "four of a kind", "full house", "flush", "straight", "three of a kind",
                "two pair", "pair")


def _high_cards(cards: list[Card]) -> Hand:
    ordered = sorted(cards)
    return [ordered[-1]] + ordered[:4]


def divide_hands(cards: list[Card]) -> tuple[Hand, Hand, Hand]:
    """(front, middle, back) for 13 distinct cards, by the paper's greedy search."""
    remaining = list(cards)
    hands: list[Hand] = []
    for category in SEARCH_ORDER:
        while len(hands) < 2:
            hand = _find(category, remaining, first_hand=not hands)
            if hand is None:
                break
            hands.append(hand)
            remaining = [c for c in remaining if c not in hand]
        if len(hands) == 2:
            break
    while len(hands) < 2:
        hand = _high_cards(remaining)
        hands.append(hand)
        remaining = [c for c in remaining if c not in hand]
    back, middle = hands
    if evaluate(middle) > evaluate(back):  # two hands of one category may come out in either order
        back, middle = middle, back
    return remaining, middle, back
