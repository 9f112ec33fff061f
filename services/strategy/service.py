"""The strategy service: ``{prefix}/strategy/@cmd/arrange`` and ``{prefix}/strategy/state``."""
from __future__ import annotations

from dataclasses import dataclass

import zenoh

from services.core.cli import run_service
from services.core.config import CellConfig
from services.core.zservice import Service
from .registry import STRATEGIES, make_judge, make_strategy
from .solver import arrangement
from .tables import DEFAULT_TABLES


@dataclass(frozen=True)
class ArrangeRequest:
    cards: tuple[str, ...]
    slots: dict[str, int] | None = None
    strategy: str | None = None

    def check(self) -> None:
        if self.strategy is not None and self.strategy not in STRATEGIES:
            raise ValueError(f"strategy: expected one of {', '.join(STRATEGIES)}, got {self.strategy!r}")


class StrategyService:
    def __init__(self, session: zenoh.Session, config: CellConfig):
        settings = config.strategy
        self.default = settings.strategy.value
        self.strategies = {name: make_strategy(name, settings.tables, settings.monte_carlo_s, settings.seed)
                           for name in STRATEGIES}
        self.judge = make_judge(settings.tables)
        self.service = Service(session, config.prefix, "strategy", {
            "strategy": self.default, "strategies": list(STRATEGIES), "tables": settings.tables or str(DEFAULT_TABLES),
            "tables_meta": self.judge.tables.meta, "monte_carlo_s": settings.monte_carlo_s, "arranged": 0})
        self.service.command("arrange", self.arrange, ArrangeRequest)

    def arrange(self, request: ArrangeRequest) -> dict:
        strategy = self.strategies[request.strategy or self.default]
        result = arrangement(list(request.cards), strategy, self.judge, request.slots)
        self.service.update_state(arranged=self.service.state["arranged"] + 1)
        return result

    def close(self) -> None:
        self.service.close()


def main(argv=None) -> int:
    return run_service("poker-strategy", "Chinese poker strategy service", StrategyService, argv)
