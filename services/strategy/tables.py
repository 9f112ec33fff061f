"""Per-row win-probability tables learned by self-play (Hankin's near-optimal approach).

A table gives, for every possible hand value of a row, the probability that it beats the same
row of an opponent who plays the table strategy (a tie counts half). Learning is fictitious
play: deal hands, arrange each as the best response to the current tables, take the rows'
value distributions as the new opponent, and blend with the running average.
"""
from __future__ import annotations

import ast
import sys
import time
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from pathlib import Path

import numpy as np

from services.core.errors import ConfigError

from .evaluator import evaluate3, evaluate5
from .scoring import Scoring
from .splits import deal_values, split_index

DEFAULT_TABLES = Path(__file__).with_name("tables.npz")


@lru_cache(maxsize=None)
def all_values() -> tuple[np.ndarray, np.ndarray]:
    """Every distinct 5-card value and every distinct 3-card value, sorted."""
    deck = np.arange(52)
    five = np.unique(evaluate5(np.array(list(combinations(deck, 5)), np.int16)))
    three = np.unique(evaluate3(np.array(list(combinations(deck, 3)), np.int16)))
    return five, three


@dataclass(frozen=True)
class WinTables:
    values5: np.ndarray
    values3: np.ndarray
    front: np.ndarray  # P(win) per values3 entry
    middle: np.ndarray  # per values5 entry
    back: np.ndarray
    meta: dict

    def win_probability(self, row: str, values: np.ndarray) -> np.ndarray:
        table, keys = (self.front, self.values3) if row == "front" else (getattr(self, row), self.values5)
        return table[np.searchsorted(keys, values)]

    def save(self, path: Path) -> None:
        np.savez_compressed(path, values5=self.values5, values3=self.values3, front=self.front.astype(np.float32),
                            middle=self.middle.astype(np.float32), back=self.back.astype(np.float32),
                            meta=np.array(repr(self.meta)))

    @classmethod
    def load(cls, path: str | Path = DEFAULT_TABLES) -> "WinTables":
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"{path}: no win-probability tables (make them with 'poker-strategy learn')")
        try:
            with np.load(path) as data:
                tables = cls(data["values5"], data["values3"], data["front"].astype(np.float64),
                             data["middle"].astype(np.float64), data["back"].astype(np.float64),
                             ast.literal_eval(str(data["meta"])))
        except (OSError, ValueError, KeyError, SyntaxError, zipfile.BadZipFile, EOFError) as exc:
            raise ConfigError(f"{path}: not win-probability tables as 'poker-strategy learn' writes them "
                              f"({type(exc).__name__}: {str(exc)[:120]})") from None
        if tables.front.shape != tables.values3.shape or not tables.middle.shape == tables.back.shape == tables.values5.shape:
            raise ConfigError(f"{path}: the tables' rows do not match their hand values")
        return tables


def _win_given(samples: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """P(sample < key) + 0.5 P(sample == key) for every key."""
    s = np.sort(samples)
    below = np.searchsorted(s, keys, side="left")
    upto = np.searchsorted(s, keys, side="right")
    return (below + 0.5 * (upto - below)) / len(s)


def uniform_tables() -> WinTables:
    """Round zero: opponents' rows are random hands."""
    five, three = all_values()
    rng = np.random.default_rng(12345)
    hands = np.argsort(rng.random((200_000, 52)), axis=1)[:, :5]
    v5 = evaluate5(hands)
    v3 = evaluate3(hands[:, :3])
    p5 = _win_given(v5, five)
    return WinTables(five, three, _win_given(v3, three), p5, p5, {"rounds": 0})


def best_split(cards: np.ndarray, tables: WinTables, scoring: Scoring) -> tuple[int, float, np.ndarray]:
    """(split number, expected points against three opponents, its row values) under ``tables``."""
    idx = split_index()
    dv = deal_values(cards)
    pf = tables.win_probability("front", dv.v3)[idx.front[dv.valid]]
    pm = tables.win_probability("middle", dv.v5)[idx.middle[dv.valid]]
    pb = tables.win_probability("back", dv.v5)[idx.back[dv.valid]]
    ev = scoring.expected_pair_score(pf, pm, pb)
    k = int(np.argmax(ev))
    split = int(dv.valid[k])
    rows = np.array([dv.v3[idx.front[split]], dv.v5[idx.middle[split]], dv.v5[idx.back[split]]])
    return split, 3 * float(ev[k]), rows


def learn_tables(seed: int = 0, rounds: int = 16, deals: int = 6000, scoring: Scoring = Scoring(),
                 progress=True) -> WinTables:
    """Fictitious play from uniform tables; reports progress per round."""
    tables = uniform_tables()
    rng = np.random.default_rng(seed)
    started = time.time()
    for r in range(1, rounds + 1):
        rows = np.zeros((deals, 3), np.int64)
        for d in range(deals):
            cards = rng.permutation(52)[:13]
            rows[d] = best_split(cards, tables, scoring)[2]
        new = [_win_given(rows[:, 0], tables.values3), _win_given(rows[:, 1], tables.values5),
               _win_given(rows[:, 2], tables.values5)]
        w = 1.0 / (r + 1)  # running average of best responses, round zero included
        blended = [(1 - w) * old + w * n for old, n in zip((tables.front, tables.middle, tables.back), new)]
        tables = WinTables(tables.values5, tables.values3, *blended,
                           {"seed": seed, "rounds": r, "deals_per_round": deals})
        if progress:
            print(f"round {r}/{rounds}: {deals} deals, {time.time() - started:.0f} s", file=sys.stderr, flush=True)
    return tables
