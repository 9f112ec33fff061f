"""Strategy: evaluator order against peer libraries, scoring, the paper's greedy split and its
five situations, the strongest split, the service over Zenoh."""
from __future__ import annotations

from itertools import combinations

import eval7
import numpy as np
import pytest

from services.core.cards import Card, parse_cards
from services.core.errors import CardError, RemoteError
from services.strategy.evaluator import evaluate, evaluate3, evaluate5, describe
from services.strategy.duel import duel
from services.strategy.greedy import divide_hands
from services.strategy.registry import make_judge, make_strategy
from services.strategy.scoring import FOUL, Scoring, row_values, table_scores
from services.strategy.solver import arrangement

EVAL7_RANKS = "23456789TJQKA"
SUITS = "cdhs"


def eval7_card(index: int) -> eval7.Card:
    return eval7.Card(EVAL7_RANKS[index >> 2] + SUITS[index & 3])


def same_order(ours: np.ndarray, theirs: np.ndarray) -> bool:
    """Both value lists sort the hands alike, ties included."""
    return np.array_equal(np.unique(ours, return_inverse=True)[1], np.unique(theirs, return_inverse=True)[1])


def test_every_three_card_hand_orders_as_eval7():
    hands = np.array(list(combinations(range(52), 3)))
    ours = evaluate3(hands)
    theirs = np.array([eval7.evaluate([eval7_card(i) for i in h]) for h in hands])
    assert same_order(ours, theirs)


def _five_card_sample(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.argsort(rng.random((n, 52)), axis=1)[:, :5]


def test_five_card_order_equals_phevaluator_on_a_large_sample():
    from phevaluator import _pheval

    hands = _five_card_sample(200_000, 0)
    ours = evaluate5(hands)
    theirs = -np.array([_pheval.evaluate_5cards(*map(int, h)) for h in hands])
    assert same_order(ours, theirs)


@pytest.mark.slow
def test_all_five_card_hands_order_as_phevaluator():
    from phevaluator import _pheval

    hands = np.array(list(combinations(range(52), 5)), np.int8)
    ours = evaluate5(hands)
    theirs = -np.array([_pheval.evaluate_5cards(*map(int, h)) for h in hands])
    assert same_order(ours, theirs)


def v(cards: str) -> int:
    return evaluate(parse_cards(cards.split()))


def test_values_compare_across_sizes_and_the_wheel_is_lowest():
    assert v("KS KH 5D") < v("KD KC 9S 5H 3C")  # a front pair loses to the same pair with better kickers
    assert v("QS QH QD") > v("AS AH KD KC QC")  # front trips beat two pair
    assert v("AS 2H 3D 4C 5S") < v("2S 3H 4D 5C 6S") < v("10S JH QD KC AS")
    assert describe(v("AS 2H 3D 4C 5S")) == "straight"
    assert v("AS KS QS JS 9S") == v("AH KH QH JH 9H")  # suits never break ties


def test_scoring_scoop_foul_and_tie():
    s = Scoring()
    a = np.array([v("AS KH 2D"), v("9S 9H 4D 3C 2C"), v("JS JH JD 5C 6D")])
    b = np.array([v("QS JD 2C"), v("8S 8H 4H 3S 2S"), v("10S 10H 10D 5S 6H")])
    assert s.pair_scores(a, b) == 6 and s.pair_scores(b, a) == -6  # scoop doubles 3 rows
    mixed = np.array([v("QS JD 2C"), v("9D 9C 5D 3D 2H"), v("AS AH AD 5D 6S")])
    assert s.pair_scores(a, mixed) == 1 - 1 - 1  # no scoop: rows only
    assert s.pair_scores(a, np.array([v("AD KD 2H"), v("9D 9C 4C 3H 2H"), v("10C 10S 10D 5H 6C")])) == 1  # two tied rows score 0
    fouled = row_values(v("AS AD AH"), v("2C 3D 5H 7S 9C"), v("KC KD 4H 6S 8C"))
    assert (fouled == FOUL).all()
    assert s.pair_scores(b, fouled) == 6  # a foul loses every row, so it is scooped
    assert s.pair_scores(fouled, fouled) == 0
    scores = table_scores([a, b, fouled, a])
    assert scores.sum() == 0 and scores[2] == -18


def split_of(text: str):
    front, middle, back = divide_hands(parse_cards(text.split(), count=13))
    return ({str(c) for c in front}, {str(c) for c in middle}, {str(c) for c in back})


def test_greedy_straight_four_kings_two_pairs_breaks_the_smaller_pair():
    front, middle, back = split_of("3S 4H 5D 6C 7S KS KH KD KC QS QH 9D 9C")
    assert {"KS", "KH", "KD", "KC"} < back and len(back & {"9D", "9C"}) == 1
    assert middle == {"3S", "4H", "5D", "6C", "7S"}
    assert {"QS", "QH"} < front


def test_greedy_six_suited_full_house_and_pair():
    front, middle, back = split_of("2H 5H 7H 9H JH AH KC KD KS 3C 3D 8C 8S")
    assert back == {"KC", "KD", "KS", "3C", "3D"}
    assert middle == {"AH", "2H", "5H", "7H", "9H"}  # the largest heart and the four smallest
    assert front == {"JH", "8C", "8S"}


def test_greedy_four_pairs_and_straight_flush():
    front, middle, back = split_of("5S 6S 7S 8S 9S AH AD QH QC 10D 10C 3H 3C")
    assert back == {"5S", "6S", "7S", "8S", "9S"}
    assert {"AH", "AD", "3H", "3C"} < middle  # the largest and the smallest pair
    assert {"QH", "QC"} < front and len(front & {"10D", "10C"}) == 1


def test_greedy_trips_and_ten_unrelated_cards():
    front, middle, back = split_of("8S 8H 8D 2C 3D 4H 6S 7C 9D JH QS KC AD")  # no fives, no tens: no straight
    assert back == {"8S", "8H", "8D", "2C", "3D"}  # the two smallest cards
    assert middle == {"AD", "4H", "6S", "7C", "9D"}  # the largest and the four smallest of the rest
    assert front == {"JH", "QS", "KC"}


def test_greedy_keeps_the_jacks_whole():
    front, middle, back = split_of("KS KH KD QS QH QD JS JH JD 5C 5D 3C 3H")
    assert back == {"KS", "KH", "KD", "3C", "3H"}
    assert middle == {"QS", "QH", "QD", "5C", "5D"}
    assert front == {"JS", "JH", "JD"}


@pytest.mark.parametrize("cards,named", [
    ("AS KS", "expected 13 cards, got 2"),
    ("AS KS QS JS 10S 9S 8S 7S 6S 5S 4S 3S 1S", "'1S'"),
    ("AS KS QS JS 10S 9S 8S 7S 6S 5S 4S 3S AX", "'AX'"),
    ("AS KS QS JS 10S 9S 8S 7S 6S 5S 4S 3S as", "AS is given twice"),
])
def test_input_checks_name_the_card(cards, named):
    with pytest.raises(CardError) as err:
        arrangement(cards.split(), make_strategy("greedy"), make_judge())
    assert named in str(err.value)


def random_hands(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield [Card.from_index(int(i)) for i in rng.permutation(52)[:13]]


def test_no_strategy_fouls():
    for cards in random_hands(2000, 7):
        for strategy in (make_strategy("greedy"), make_strategy("optimal")):
            front, middle, back = strategy.split(cards)
            assert sorted(front + middle + back) == sorted(cards)
            assert evaluate(front) <= evaluate(middle) <= evaluate(back), (strategy.name, cards)


def test_optimal_beats_greedy_at_a_table_of_sampled_opponents():
    """Scored by play, not by the tables the optimal split maximises: duplicate deals, exact
    scoring against the three opponents' real hands, optimal alone against three greedy."""
    result = duel(make_strategy("optimal"), make_strategy("greedy"), deals=400, seed=11, progress=False)
    assert result["ci95"][0] > 0, result
    mirror = duel(make_strategy("greedy"), make_strategy("greedy"), deals=50, seed=11, progress=False)
    assert mirror["mean"] == 0  # the duplicate deal cancels the cards' luck exactly


def test_monte_carlo_refinement_returns_a_legal_split():
    refined = make_strategy("optimal", monte_carlo_s=0.05)
    for cards in random_hands(5, 3):
        front, middle, back = refined.split(cards)
        assert evaluate(front) <= evaluate(middle) <= evaluate(back)


def test_arrangement_keeps_slots_and_reports_categories():
    cards = "2H 5H 7H 9H JH AH KC KD KS 3C 3D 8C 8S".split()
    slots = {c: 12 - i for i, c in enumerate(cards)}
    result = arrangement(cards, make_strategy("optimal"), make_judge(), slots)
    assert result["slots"] == slots
    assert sorted(result["front"] + result["middle"] + result["back"]) == sorted(cards)
    assert set(result["categories"]) == {"front", "middle", "back"}
    assert isinstance(result["expected_points"], float)
    with pytest.raises(CardError, match="no rack slot given for card"):
        arrangement(cards, make_strategy("greedy"), make_judge(), {c: i for i, c in enumerate(cards[:12])})


def test_strategy_service_over_zenoh(sessions):
    from services.core.config import CellConfig
    from services.core.zservice import Client, wait_until
    from services.strategy.service import StrategyService

    service = StrategyService(sessions(), CellConfig())
    client = Client(sessions(), "poker/t1")
    assert wait_until(lambda: client.alive("strategy"), 3)
    cards = "3S 4H 5D 6C 7S KS KH KD KC QS QH 9D 9C".split()
    reply = client.call("strategy", "arrange", {"cards": cards, "strategy": "greedy"})
    assert reply["categories"]["back"] == "four of a kind" and reply["strategy"] == "greedy"
    best = client.call("strategy", "arrange", {"cards": cards})
    assert best["expected_points"] >= reply["expected_points"]
    with pytest.raises(RemoteError) as err:
        client.call("strategy", "arrange", {"cards": cards[:12] + ["ZZ"]})
    assert err.value.code == "bad_request" and "'ZZ'" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("strategy", "arrange", {"cards": cards, "strategy": "lucky"})
    assert err.value.code == "bad_request" and "lucky" in err.value.message
    state = client.state("strategy")
    assert state["strategy"] == "optimal" and state["arranged"] == 2
    service.close()
