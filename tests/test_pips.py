"""The big pips as a witness of each slot's suit: a read whose suit the pips surely contradict is
refused, and the conductor takes another photo."""
from __future__ import annotations

import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest

from services.core.cards import DETECTOR_CLASSES, RANKS, SUITS, parse_card
from services.core.config import CellConfig
from services.core.decks import SHIPPED_DECKS, resolve_deck
from services.core.errors import ConfigError
from services.core.optics import highlight
from services.detector.corners import SHIPPED_CORNERS, CornerClassifier
from services.detector.filters import in_bands
from services.detector.pips import (SHIPPED_PIPS, PipsReader, pips_objection, rank_objection, rank_probabilities,
                                    suit_probabilities)
from services.detector.service import RackReader
from sim.photos import nudged_camera
from sim.twin import Twin
from tests.conftest import crop_offset, twin_rack_photo


def card_indices(*names: str) -> np.ndarray:
    return np.array([DETECTOR_CLASSES.index(n) for n in names])


def sure_of(suit: str, p: float) -> np.ndarray:
    """One slot's suit probabilities: ``suit`` at ``p``, the rest shared."""
    row = np.full(len(SUITS), (1 - p) / (len(SUITS) - 1))
    row[SUITS.index(suit)] = p
    return row


def test_suit_probabilities_sum_each_suits_cards():
    cards = np.zeros((2, 52))
    cards[0, card_indices("2C", "KC")] = 0.4
    cards[0, DETECTOR_CLASSES.index("2S")] = 0.2
    cards[1, :] = 1 / 52
    suits = suit_probabilities(cards)
    assert suits[0] == pytest.approx([0.8 if s == "C" else 0.2 if s == "S" else 0.0 for s in SUITS])
    assert suits[1] == pytest.approx([0.25] * 4)


def test_rank_probabilities_sum_each_ranks_cards():
    cards = np.zeros((1, 52))
    cards[0, card_indices("9C", "9H")] = 0.35
    cards[0, DETECTOR_CLASSES.index("5C")] = 0.3
    ranks = rank_probabilities(cards)[0]
    assert ranks[RANKS.index("9")] == pytest.approx(0.7) and ranks[RANKS.index("5")] == pytest.approx(0.3)


def test_a_card_read_alone_on_a_washed_rank_needs_its_pips_to_read_that_rank():
    read = card_indices("5C", "KD", "9H")
    ranks = np.zeros((3, len(RANKS)))
    ranks[0, RANKS.index("9")], ranks[0, RANKS.index("5")] = 0.9, 0.1  # a 9's pips under a 5's washed index
    ranks[1, RANKS.index("K")] = 1.0
    ranks[2, RANKS.index("9")] = 0.6
    none = np.zeros(3, bool)
    assert rank_objection(read, ranks, none, 0.5) is None  # nothing read alone on a washed rank
    assert rank_objection(read, ranks, np.array([True, False, False]), 0.5) == (
        "slot 0: read 5C with its rank washed out and no index found, and its pips do not read a 5 (0.10 < 0.50)")
    assert rank_objection(read, ranks, np.array([True, False, False]), 0.1) is None
    assert rank_objection(read, ranks, np.array([False, False, True]), 0.5) is None  # its pips read its 9
    assert rank_objection(read, ranks, np.array([False, True, False]), 0.5).startswith(
        "slot 1: read KD with its rank washed out and no index found, and a court's or an ace's pips do not show its rank")


def test_the_pips_refuse_a_number_card_whose_suit_they_surely_read_otherwise_never_a_court_or_an_ace():
    read = card_indices("2S", "AH", "KD", "10C")
    agree = np.stack([sure_of("S", 0.95), sure_of("H", 0.9), sure_of("D", 0.9), sure_of("C", 0.99)])
    assert pips_objection(read, agree, 0.9) is None
    two_of_clubs = agree.copy()
    two_of_clubs[0] = sure_of("C", 0.93)
    assert pips_objection(read, two_of_clubs, 0.9) == "slot 0: read 2S, but its pips read as C (0.93 >= 0.90)"
    assert pips_objection(read, two_of_clubs, 0.95) is None  # not sure enough to object
    ten = agree.copy()
    ten[3] = sure_of("S", 0.9)
    assert pips_objection(read, ten, 0.85) == "slot 3: read 10C, but its pips read as S (0.90 >= 0.85)"
    ornaments = agree.copy()
    ornaments[1], ornaments[2] = sure_of("D", 0.99), sure_of("H", 0.99)  # an ace's pip, a court's picture
    assert pips_objection(read, ornaments, 0.9) is None


def test_a_classifier_of_another_view_is_refused_as_the_pips_witness_by_name():
    twin = Twin(CellConfig())
    try:
        with pytest.raises(ConfigError, match="not a pips classifier"):
            PipsReader(CornerClassifier(SHIPPED_CORNERS), twin.geometry, CellConfig().camera.intrinsics)
    finally:
        twin.close()
    config = CellConfig()
    with pytest.raises(ConfigError, match="not found"):
        RackReader(replace(config, detector=replace(config.detector, pips="/nowhere/pips.onnx")))


def test_the_shipped_pips_read_each_number_cards_suit_on_a_twin_rack_photo():
    config = CellConfig()
    photo, cards = twin_rack_photo(31)
    reader = RackReader(config)
    assert reader.pips.classifier.path == SHIPPED_PIPS
    reply, _ = reader.read(photo)
    assert reply["ok"], reply["problem"]
    suits = suit_probabilities(reader.pips.cards(photo, crop_offset(reader, in_bands(reader.detect(photo), reader.bands))))
    numbers = [s for s, c in enumerate(map(str, cards)) if c[:-1] not in ("J", "Q", "K", "A")]
    assert [SUITS[int(suits[s].argmax())] for s in numbers] == [str(cards[s])[-1] for s in numbers]


def test_an_index_whose_suit_sign_lies_is_refused_by_the_pips(tmp_path):
    """A deck whose 2 of clubs wears the 2 of spades' index: every index reader reads 2S; the
    pips are clubs, so the read is refused naming the slot, and with the witness off it is not."""
    deck = tmp_path / "liar"
    shutil.copytree(SHIPPED_DECKS / "knoll", deck)
    faces = resolve_deck("knoll").faces
    liar_box, honest_box = (faces[parse_card(n)].boxes[0] for n in ("2C", "2S"))  # the top-left index
    liar, honest = (cv2.imread(str(deck / f"{n}.png"), cv2.IMREAD_UNCHANGED) for n in ("2C", "2S"))
    left, top = (int(min(a, b)) for a, b in zip(liar_box[:2], honest_box[:2]))  # both indices' union
    right, bottom = (int(np.ceil(max(a, b))) + 1 for a, b in zip(liar_box[2:], honest_box[2:]))
    liar[top:bottom, left:right] = honest[top:bottom, left:right]
    cv2.imwrite(str(deck / "2C.png"), liar)
    twin = Twin(CellConfig())
    try:
        cards = [parse_card(c) for c in ("3D", "2C", "4H", "5S", "6D", "7C", "8H", "9S", "10D", "AC", "AH", "QS", "KD")]
        twin.deal(cards=cards, deck=resolve_deck(str(deck)))
        twin.fill_rack(cards)
        photo = twin.render(nudged_camera(twin.geometry, [0] * 6))  # from the photo pose
    finally:
        twin.close()
    config = CellConfig()
    off = RackReader(replace(config, detector=replace(config.detector, pips="off"))).read(photo)[0]
    assert off["ok"] and off["cards"][1]["card"] == "2S"  # the index alone is believed
    on = RackReader(config).read(photo)[0]
    assert not on["ok"] and on["problem"].startswith("slot 1: read 2S, but its pips read as C")


def test_a_highlight_over_a_rank_washes_it_out_and_the_pips_then_witness_a_card_read_alone_there():
    """A lamp's highlight over slot 1's rank (a 5D): that slot's rank is washed out and the others'
    are not; read alone there, a 9D is refused by its pips and the 5D is not; a court read alone
    there is refused, as the pips of a court show no rank; read with its index found, no objection."""
    photo, cards = twin_rack_photo(31)
    assert [str(c) for c in cards[:5]] == ["9D", "5D", "7H", "8C", "JC"]
    reader = RackReader(CellConfig())
    offset = crop_offset(reader, in_bands(reader.detect(photo), reader.bands))
    x, y = reader.slot_pixels[1] + offset
    lit = highlight(photo, (int(x), int(y) - 12), (30, 20), 0, 1.0)
    washed = reader.pips.washed_ranks(lit, offset)
    assert washed[1] >= 0.5 and np.delete(washed, 1).max() < 0.05
    assert reader.pips.washed_ranks(photo, offset).max() < 0.05
    settings = reader.config.detector
    read = card_indices(*map(str, cards))
    alone = np.arange(13) == 1

    def objection(card: str, alone_there=alone):
        read[1] = DETECTOR_CLASSES.index(card)
        return reader.pips.objection(lit, offset, read, settings.pips_sure, alone_there, settings.alone_washed,
                                     settings.pips_rank_sure)

    assert objection("5D") is None
    assert objection("9D").startswith("slot 1: read 9D with its rank washed out and no index found, and its pips do not read a 9")
    assert objection("QD").startswith("slot 1: read QD with its rank washed out")
    assert objection("9D", np.zeros(13, bool)) is None  # the index found: the detector and the classifier read it
