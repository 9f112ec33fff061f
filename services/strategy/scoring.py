"""Scoring of Chinese poker, per pair of players: +1 / -1 per row, a scoop (all three rows won)
multiplies that pair's score, a fouled hand loses every row to everyone, ties score 0.

The scheme is a config object, so variants (royalties, other scoop bonuses) are added here and
the solvers, which only call ``pair_scores`` / ``expected_pair_score``, stay as they are.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FOUL = -1  # row value of a fouled hand: below every real hand


@dataclass(frozen=True)
class Scoring:
    row_points: float = 1.0
    scoop_multiplier: float = 2.0  # the paper: a scoop doubles that pair's score

    def pair_scores(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Score of ``a`` against ``b`` per pair; both ``[..., 3]`` row values (front, middle,
        back), a fouled hand given as FOUL in every row. Broadcasts."""
        sign = np.sign(np.asarray(a, np.int64) - np.asarray(b, np.int64))
        rows = sign.sum(-1) * self.row_points
        scoop = (np.abs(sign.sum(-1)) == 3)
        return np.where(scoop, rows * self.scoop_multiplier, rows)

    def expected_pair_score(self, pf, pm, pb) -> np.ndarray:
        """Expected score against one opponent when each row is won with probability p
        (independently) and lost otherwise."""
        pf, pm, pb = (np.asarray(p, np.float64) for p in (pf, pm, pb))
        rows = (2 * pf - 1 + 2 * pm - 1 + 2 * pb - 1) * self.row_points
        won_all = pf * pm * pb
        lost_all = (1 - pf) * (1 - pm) * (1 - pb)
        return rows + (self.scoop_multiplier - 1) * 3 * self.row_points * (won_all - lost_all)


def row_values(front: int, middle: int, back: int) -> np.ndarray:
    """Row values of a hand, or FOUL in every row when the order front <= middle <= back breaks."""
    if front <= middle <= back:
        return np.array([front, middle, back], np.int64)
    return np.full(3, FOUL, np.int64)


def table_scores(hands: list[np.ndarray], scoring: Scoring = Scoring()) -> np.ndarray:
    """Each player's total against every other player at one table (zero-sum)."""
    rows = np.stack(hands)
    return np.array([sum(scoring.pair_scores(rows[i], rows[j]) for j in range(len(rows)) if j != i)
                     for i in range(len(rows))], np.float64)
