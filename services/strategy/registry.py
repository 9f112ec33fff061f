"""Strategies by name, the one place that picks them."""
from __future__ import annotations

from functools import lru_cache

from services.core.errors import BadRequest
from .scoring import Scoring
from .solver import Greedy, Optimal, Strategy
from .tables import DEFAULT_TABLES, WinTables

STRATEGIES = ("greedy", "optimal")


@lru_cache(maxsize=4)
def load_tables(path: str = "") -> WinTables:
    return WinTables.load(path or DEFAULT_TABLES)


def make_judge(tables: str = "", scoring: Scoring = Scoring()) -> Optimal:
    """The table-based judge that reports any split's expected points."""
    return Optimal(load_tables(tables), scoring)


def make_strategy(name: str, tables: str = "", monte_carlo_s: float = 0.0, seed: int = 0,
                  scoring: Scoring = Scoring()) -> Strategy:
    if name == "greedy":
        return Greedy()
    if name == "optimal":
        return Optimal(load_tables(tables), scoring, monte_carlo_s, seed)
    raise BadRequest(f"unknown strategy {name!r} (expected one of {', '.join(STRATEGIES)})")
