"""The strategies behind one interface, and the arrangement they produce.

- ``greedy``: the paper's divide-hands algorithm;
- ``optimal``: the split with the highest expected points against three opponents under the
  learned win-probability tables, optionally refined by Monte Carlo: the non-dominated splits
  are scored exactly (scoop included) against opponents drawn from the 39 unseen cards, who
  arrange their hands with the tables, until the time budget is spent.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.core.cards import Card, parse_cards
from .evaluator import describe, evaluate
from .greedy import divide_hands
from .scoring import Scoring
from .splits import deal_values, non_dominated, split_cards, split_rows
from .tables import WinTables, best_split

Split = tuple[list[Card], list[Card], list[Card]]


class Strategy(Protocol):
    name: str

    def split(self, cards: list[Card]) -> Split:
        """(front, middle, back) for 13 distinct cards, never fouling."""


@dataclass
class Greedy:
    name: str = "greedy"

    def split(self, cards: list[Card]) -> Split:
        return divide_hands(cards)


def _as_cards(indices: np.ndarray) -> list[Card]:
    return [Card.from_index(int(i)) for i in indices]


@dataclass
class Optimal:
    tables: WinTables
    scoring: Scoring = field(default_factory=Scoring)
    monte_carlo_s: float = 0.0
    seed: int = 0
    name: str = "optimal"

    def split(self, cards: list[Card]) -> Split:
        idx = np.array([c.index for c in cards])
        if self.monte_carlo_s > 0:
            return self._refined(idx)
        split, _, _ = best_split(idx, self.tables, self.scoring)
        return tuple(_as_cards(part) for part in split_cards(idx, split))  # type: ignore[return-value]

    def _refined(self, idx: np.ndarray) -> Split:
        dv = deal_values(idx)
        rows = split_rows(dv, dv.valid)
        keep = non_dominated(rows)
        candidates, cand_rows = dv.valid[keep], rows[keep]
        unseen = np.setdiff1d(np.arange(52), idx)
        rng = np.random.default_rng([self.seed, *idx.tolist()])
        totals = np.zeros(len(candidates))
        deadline = time.perf_counter() + self.monte_carlo_s
        samples = 0
        while time.perf_counter() < deadline or samples == 0:
            deal = rng.permutation(unseen)
            for opponent in deal.reshape(3, 13):
                opp_rows = best_split(opponent, self.tables, self.scoring)[2]
                totals += self.scoring.pair_scores(cand_rows, opp_rows[None])
            samples += 1
        best = int(candidates[int(np.argmax(totals))])
        return tuple(_as_cards(part) for part in split_cards(idx, best))  # type: ignore[return-value]

    def expected_points(self, front, middle, back) -> float:
        """Expected points against three opponents playing the tables."""
        p = [float(self.tables.win_probability(row, np.array([evaluate(hand)]))[0])
             for row, hand in (("front", front), ("middle", middle), ("back", back))]
        return 3 * float(self.scoring.expected_pair_score(*p))


def arrangement(cards_text: list[str], strategy: Strategy, judge: Optimal,
                slots: dict[str, int] | None = None) -> dict:
    """The arrangement of DESIGN.md (front, middle, back, slots) plus each row's category and
    the expected points of the split under the learned tables. Input checks are the paper's:
    13 cards, valid ranks and suits, no duplicates; every card keeps its rack slot."""
    cards = parse_cards(cards_text, count=13)
    slot_of = _slots(cards, slots)
    front, middle, back = strategy.split(cards)
    rows = {"front": front, "middle": middle, "back": back}
    result = {name: [str(c) for c in sorted(hand, reverse=True)] for name, hand in rows.items()}
    result["slots"] = {str(c): slot_of[c] for c in cards}
    result["categories"] = {name: describe(evaluate(hand)) for name, hand in rows.items()}
    result["expected_points"] = round(judge.expected_points(front, middle, back), 4)
    result["strategy"] = strategy.name
    return result


def _slots(cards: list[Card], slots: dict[str, int] | None) -> dict[Card, int]:
    from services.core.errors import CardError

    if slots is None:
        return {c: i for i, c in enumerate(cards)}
    parsed = {}
    for text, slot in slots.items():
        card = parse_cards([text])[0]
        if card not in cards:
            raise CardError(f"slot given for card {card}, which is not among the 13 cards")
        if not isinstance(slot, int) or isinstance(slot, bool) or not 0 <= slot < 13:
            raise CardError(f"card {card}: slot {slot!r} is not a rack slot 0..12")
        parsed[card] = slot
    missing = [str(c) for c in cards if c not in parsed]
    if missing:
        raise CardError(f"no rack slot given for card {missing[0]}")
    if len(set(parsed.values())) != 13:
        raise CardError("two cards are given the same rack slot")
    return parsed
