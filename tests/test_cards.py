"""Card notation: canonical output, lenient input, clear errors, the detector's class order."""
import pytest

from services.core.cards import DETECTOR_CLASSES, Card, parse_card, parse_cards
from services.core.errors import CardError


def test_parse_and_format():
    assert str(parse_card("AS")) == "AS"
    assert str(parse_card("10h")) == "10H"
    assert str(parse_card("Td")) == "10D"
    assert str(parse_card(" qc ")) == "QC"
    assert parse_card("2C") == Card(0, 0) and parse_card("AS").index == 51


@pytest.mark.parametrize("text,what", [("1S", "rank"), ("AX", "suit"), ("", "not a card"), ("11H", "rank")])
def test_bad_cards_are_named(text, what):
    with pytest.raises(CardError) as err:
        parse_card(text)
    assert what in str(err.value) and repr(text) in str(err.value)


def test_duplicates_and_count():
    with pytest.raises(CardError, match="AS is given twice"):
        parse_cards(["AS", "KD", "as"])
    with pytest.raises(CardError, match="expected 13 cards, got 2"):
        parse_cards(["AS", "KD"], count=13)


def test_roboflow_class_order():
    assert DETECTOR_CLASSES[:5] == ("10C", "10D", "10H", "10S", "2C")
    assert DETECTOR_CLASSES[-4:] == ("QC", "QD", "QH", "QS")
    assert DETECTOR_CLASSES.index("AS") == 39 and len(set(DETECTOR_CLASSES)) == 52
