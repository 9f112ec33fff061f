"""Every way to split 13 cards into a front of 3, a middle of 5 and a back of 5, as index arrays
into the 1,287 five-card and 286 three-card subsets, so a deal is scored with a few gathers."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np

from .evaluator import evaluate3, evaluate5


@dataclass(frozen=True)
class SplitIndex:
    five: np.ndarray  # [1287, 5] positions
    three: np.ndarray  # [286, 3] positions
    back: np.ndarray  # [72072] index into five
    middle: np.ndarray  # [72072] index into five
    front: np.ndarray  # [72072] index into three


@lru_cache(maxsize=None)
def split_index() -> SplitIndex:
    five = list(combinations(range(13), 5))
    three = list(combinations(range(13), 3))
    five_id = {sum(1 << p for p in c): i for i, c in enumerate(five)}
    three_id = {sum(1 << p for p in c): i for i, c in enumerate(three)}
    full = (1 << 13) - 1
    back, middle, front = [], [], []
    for b, combo in enumerate(five):
        rest = [p for p in range(13) if p not in combo]
        rest_mask = full ^ sum(1 << p for p in combo)
        for m in combinations(rest, 5):
            m_mask = sum(1 << p for p in m)
            back.append(b)
            middle.append(five_id[m_mask])
            front.append(three_id[rest_mask ^ m_mask])
    return SplitIndex(np.array(five, np.intp), np.array(three, np.intp), np.array(back, np.intp),
                      np.array(middle, np.intp), np.array(front, np.intp))


@dataclass(frozen=True)
class DealValues:
    """The values of every subset of one deal and the non-fouling splits."""

    v5: np.ndarray  # [1287]
    v3: np.ndarray  # [286]
    valid: np.ndarray  # [K] split numbers that do not foul


def deal_values(cards: np.ndarray) -> DealValues:
    idx = split_index()
    v5 = evaluate5(cards[idx.five])
    v3 = evaluate3(cards[idx.three])
    vb, vm, vf = v5[idx.back], v5[idx.middle], v3[idx.front]
    return DealValues(v5, v3, np.flatnonzero((vf <= vm) & (vm <= vb)))


def split_cards(cards: np.ndarray, split: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    idx = split_index()
    return (cards[idx.three[idx.front[split]]], cards[idx.five[idx.middle[split]]],
            cards[idx.five[idx.back[split]]])


def split_rows(dv: DealValues, splits: np.ndarray) -> np.ndarray:
    """[len(splits), 3] row values (front, middle, back)."""
    idx = split_index()
    return np.stack([dv.v3[idx.front[splits]], dv.v5[idx.middle[splits]], dv.v5[idx.back[splits]]], -1)


def non_dominated(rows: np.ndarray) -> np.ndarray:
    """Positions of the rows that no other row matches or beats in all three values (one
    position per distinct row)."""
    # back desc, then middle desc, then front desc: a row can only be dominated by earlier ones
    order = np.lexsort((-rows[:, 0], -rows[:, 1], -rows[:, 2]))
    ordered = rows[order]
    # among equal (back, middle) only the first (largest front) can survive
    first = np.ones(len(order), bool)
    first[1:] = (ordered[1:, 1:] != ordered[:-1, 1:]).any(1)
    keep = []
    stair_m = np.zeros(0, np.int64)
    stair_f = np.zeros(0, np.int64)
    for i in np.flatnonzero(first):
        f, m = ordered[i, 0], ordered[i, 1]
        if ((stair_m >= m) & (stair_f >= f)).any():
            continue
        keep.append(order[i])
        survivors = ~((m >= stair_m) & (f >= stair_f))
        stair_m = np.append(stair_m[survivors], m)
        stair_f = np.append(stair_f[survivors], f)
    return np.array(sorted(keep), np.intp)
