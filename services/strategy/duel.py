"""Duplicate-deal matches: every 4-player deal is replayed with strategy A in each seat and
B in the other three, so the luck of the cards cancels out."""
from __future__ import annotations

import sys
import time

import numpy as np

from services.core.cards import Card
from .evaluator import evaluate
from .scoring import Scoring, row_values
from .solver import Strategy


def _rows(strategy: Strategy, hand: list[Card]) -> np.ndarray:
    front, middle, back = strategy.split(hand)
    return row_values(evaluate(front), evaluate(middle), evaluate(back))


def duel(a: Strategy, b: Strategy, deals: int, seed: int, scoring: Scoring = Scoring(), progress: bool = True) -> dict:
    """Mean points per deal of A (alone at a table of three B) with a 95 % confidence interval."""
    rng = np.random.default_rng(seed)
    per_deal = np.zeros(deals)
    started = time.time()
    for d in range(deals):
        order = rng.permutation(52)
        hands = [[Card.from_index(int(i)) for i in order[13 * s:13 * (s + 1)]] for s in range(4)]
        rows_a = [_rows(a, h) for h in hands]
        rows_b = [_rows(b, h) for h in hands]
        seat_scores = [sum(scoring.pair_scores(rows_a[s], rows_b[o]) for o in range(4) if o != s) for s in range(4)]
        per_deal[d] = float(np.mean(seat_scores))
        if progress and (d + 1) % max(1, deals // 20) == 0:
            print(f"\rduel {d + 1}/{deals} mean {per_deal[:d + 1].mean():+.4f} "
                  f"({time.time() - started:.0f} s)", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    mean = float(per_deal.mean())
    half = 1.96 * float(per_deal.std(ddof=1)) / np.sqrt(deals) if deals > 1 else float("inf")
    return {"a": a.name, "b": b.name, "deals": deals, "seed": seed, "mean": mean,
            "ci95": [mean - half, mean + half], "wall_s": round(time.time() - started, 1)}
