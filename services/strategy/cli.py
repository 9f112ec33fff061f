"""``poker-strategy``: the strategy service and its commands.

    poker-strategy [serve] [--config FILE]
    poker-strategy arrange CARD x13 [--strategy greedy|optimal] [--json]
    poker-strategy duel A B --deals N --seed S [--json]
    poker-strategy learn [--seed S] [--rounds R] [--deals N] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import sys

from services.core.cli import service_or_command
from services.core.errors import PokerError


def _arrange(args) -> int:
    from .registry import make_judge, make_strategy
    from .solver import arrangement

    result = arrangement(args.cards, make_strategy(args.strategy, monte_carlo_s=args.monte_carlo), make_judge())
    if args.json:
        print(json.dumps(result))
        return 0
    for row in ("front", "middle", "back"):
        print(f"{row:>6}: {' '.join(result[row]):<20} {result['categories'][row]}")
    print(f"expected points against three opponents: {result['expected_points']:+.3f} ({result['strategy']})")
    return 0


def _duel(args) -> int:
    from .duel import duel
    from .registry import make_strategy

    result = duel(make_strategy(args.a, monte_carlo_s=args.monte_carlo), make_strategy(args.b, monte_carlo_s=args.monte_carlo),
                  args.deals, args.seed, progress=not args.json)
    if args.json:
        print(json.dumps(result))
    else:
        lo, hi = result["ci95"]
        print(f"{args.a} vs {args.b}: {result['mean']:+.4f} points per deal (95% CI {lo:+.4f} .. {hi:+.4f}) "
              f"over {result['deals']} duplicate deals x 4 seats")
    return 0


def _learn(args) -> int:
    from .tables import DEFAULT_TABLES, learn_tables

    tables = learn_tables(args.seed, args.rounds, args.deals)
    out = args.out or DEFAULT_TABLES
    tables.save(out)
    print(f"wrote {out}")
    return 0


def main(argv=None) -> int:
    from .service import main as serve

    return service_or_command(argv, ("arrange", "duel", "learn"), serve, _command, __doc__)


def _command(argv: list) -> int:
    parser = argparse.ArgumentParser(prog="poker-strategy")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("arrange", help="split 13 cards")
    p.add_argument("cards", nargs="+")
    p.add_argument("--strategy", default="optimal", choices=["greedy", "optimal"])
    p.add_argument("--monte-carlo", type=float, default=0.0, help="seconds of Monte Carlo refinement")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("duel", help="duplicate-deal match between two strategies")
    p.add_argument("a", choices=["greedy", "optimal"])
    p.add_argument("b", choices=["greedy", "optimal"])
    p.add_argument("--deals", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--monte-carlo", type=float, default=0.0)
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("learn", help="learn the win-probability tables by self-play")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=16)
    p.add_argument("--deals", type=int, default=5000)
    p.add_argument("--out")
    args = parser.parse_args(argv)
    try:
        return {"arrange": _arrange, "duel": _duel, "learn": _learn}[args.cmd](args)
    except PokerError as exc:
        print(f"poker-strategy {args.cmd}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
