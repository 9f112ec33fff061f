"""Strategy figures in one run: evaluator throughput beside phevaluator and eval7 on the same
hands, arrange latency (greedy, optimal without Monte Carlo), and the duel optimal vs greedy.

    python bench/bench_strategy.py [--hands 2000000] [--deals 20000] [--seed 1]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from services.core.cards import Card
from services.strategy.duel import duel
from services.strategy.evaluator import evaluate5
from services.strategy.registry import make_judge, make_strategy
from services.strategy.solver import arrangement

EVAL7_RANKS = "23456789TJQKA"


def throughput(hands: np.ndarray) -> None:
    from phevaluator import _pheval
    import eval7

    evaluate5(hands[:1000])  # tables loaded
    t = time.perf_counter()
    evaluate5(hands)
    ours = len(hands) / (time.perf_counter() - t)
    sample = hands[:200_000]
    t = time.perf_counter()
    for h in sample:
        _pheval.evaluate_5cards(int(h[0]), int(h[1]), int(h[2]), int(h[3]), int(h[4]))
    phe = len(sample) / (time.perf_counter() - t)
    cards = [[eval7.Card(EVAL7_RANKS[c >> 2] + "cdhs"[c & 3]) for c in h] for h in sample[:100_000]]
    t = time.perf_counter()
    for h in cards:
        eval7.evaluate(h)
    e7 = len(cards) / (time.perf_counter() - t)
    print(f"5-card evaluations per second, one core: ours (numpy batch) {ours / 1e6:.1f} M/s | "
          f"phevaluator {phe / 1e6:.2f} M/s | eval7 {e7 / 1e6:.2f} M/s (Python calls, same hands)")


def latency(name: str, deals: list[list[Card]]) -> None:
    strategy, judge = make_strategy(name), make_judge()
    texts = [[str(c) for c in d] for d in deals]
    arrangement(texts[0], strategy, judge)
    times = []
    for t in texts:
        t0 = time.perf_counter()
        arrangement(t, strategy, judge)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    print(f"arrange {name:<8} p50 {np.percentile(ms, 50):.3f} ms  p99 {np.percentile(ms, 99):.3f} ms ({len(ms)} deals)")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--hands", type=int, default=2_000_000)
    parser.add_argument("--deals", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    throughput(np.argsort(rng.random((args.hands, 52)), axis=1)[:, :5].astype(np.intp))
    deals = [[Card.from_index(int(i)) for i in rng.permutation(52)[:13]] for _ in range(1000)]
    latency("greedy", deals)
    latency("optimal", deals)
    result = duel(make_strategy("optimal"), make_strategy("greedy"), args.deals, args.seed, progress=False)
    lo, hi = result["ci95"]
    print(f"duel optimal vs greedy: {result['mean']:+.4f} points per deal, 95% CI [{lo:+.4f}, {hi:+.4f}], "
          f"{result['deals']} duplicate deals x 4 seats, {result['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
