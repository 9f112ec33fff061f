"""The detector's second stage: each index box it finds in a photo read again by the box
classifier, on decks held out of every training stage; its crops and their training data."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from services.core.decks import resolve_deck
from services.core.errors import ConfigError
from services.detector.boxes import BOX_CONTEXT, SHIPPED_BOXES, BoxClassifier, TwoStage, box_crop
from services.detector.corners import BOX_VIEW, SHIPPED_CORNERS
from services.detector.dataset import load_dataset
from services.detector.evaluation import evaluate_dataset
from services.detector.inference import SHIPPED_DECKS_MODEL, Model
from services.detector.synthetic import write_yolo_dataset
from tests.test_decks import SHARED_DECKS


def test_a_box_crop_is_a_square_about_the_box_its_longer_side_with_a_margin():
    image = np.zeros((200, 300, 3), np.uint8)
    image[50:110, 100:130] = 255  # a 30 x 60 box
    crop = box_crop(image, (100, 50, 130, 110))
    assert crop.shape == (48, 48, 3)
    white = crop[..., 0] > 127
    rows, cols = np.flatnonzero(white.any(1)), np.flatnonzero(white.any(0))
    assert rows[-1] - rows[0] + 1 == pytest.approx(48 / BOX_CONTEXT, abs=1.5)  # the longer side, less the margin
    assert cols[-1] - cols[0] + 1 == pytest.approx(24 / BOX_CONTEXT, abs=1.5)
    assert (rows[0] + rows[-1]) / 2 == pytest.approx(23.5, abs=1) and (cols[0] + cols[-1]) / 2 == pytest.approx(23.5, abs=1)
    edge = box_crop(image, (-20, -20, 10, 10))  # off the image: its edge repeated, not garbage
    assert edge.shape == (48, 48, 3) and edge.max() == 0


def test_the_second_stage_reads_a_held_out_deck_far_better_than_the_detector_alone(tmp_path):
    """nicu (held out of every training stage) is the detector's worst deck: it finds its indices
    but names them badly; the box classifier names them."""
    write_yolo_dataset(tmp_path, 24, 4242, (resolve_deck(str(SHARED_DECKS / "nicu")),), progress=False)
    items = load_dataset(tmp_path)
    detector = Model(SHIPPED_DECKS_MODEL)
    alone = evaluate_dataset(detector, items, progress=False)["map50"]
    both = evaluate_dataset(TwoStage(detector, BoxClassifier("cards-boxes")), items, progress=False)["map50"]
    assert alone < 0.75 and both > 0.9, (alone, both)


def test_each_box_answers_with_its_likeliest_cards_scored_by_the_detectors_confidence_in_it():
    from services.detector.boxes import box_scores, detector_cards
    from services.detector.decode import Detections
    from tests.conftest import twin_rack_photo

    photo, _ = twin_rack_photo(3)
    detector = Model(SHIPPED_DECKS_MODEL)
    found = TwoStage(detector, BoxClassifier()).detect(photo, confidence=0.001)
    alone = detector.detect(photo, confidence=0.001)
    assert len(found) and set(map(tuple, found.boxes.tolist())) <= set(map(tuple, alone.boxes.tolist()))
    for box in np.unique(found.boxes, axis=0):
        here = (found.boxes == box).all(1)
        assert here.sum() <= 3 and len(set(found.classes[here])) == here.sum()
        assert found.scores[here].sum() <= box_scores(detector_cards(Detections(box[None], np.ones(1, np.float32),
                                                                                np.zeros(1, np.int64)), alone))[0] + 1e-5
    dets = Detections(np.float32([[0, 0, 10, 20], [1, 0, 11, 20], [1, 0, 11, 20], [50, 50, 60, 70]]),
                      np.float32([0.9, 0.4, 0.6, 0.8]), np.array([5, 7, 5, 7]))
    scores = detector_cards(Detections(dets.boxes[:1], dets.scores[:1], dets.classes[:1]), dets)
    assert scores[0, 5] == pytest.approx(0.9) and scores[0, 7] == pytest.approx(0.4) and scores.sum() == pytest.approx(1.3)
    assert box_scores(scores)[0] == pytest.approx(1 - 0.1 * 0.6)  # sure of an index, if not of which card


def test_a_classifier_of_another_view_is_refused_as_a_box_classifier():
    with pytest.raises(ConfigError, match="not a classifier of detector boxes"):
        BoxClassifier(SHIPPED_CORNERS)
    assert BoxClassifier("cards-boxes").path == SHIPPED_BOXES


def test_box_crops_are_written_with_the_cards_of_the_scenes_boxes(tmp_path):
    from services.detector.cornerdata import crops_view, jittered, load_corner_crops, write_box_crops
    from services.detector.synthetic import make_scene

    decks = (resolve_deck("knoll"), resolve_deck("classic"))
    out = write_box_crops(tmp_path / "boxes", 6, 9, decks, progress=False)
    crops, classes, names = load_corner_crops([out])
    assert crops_view([out]) is BOX_VIEW and crops.shape[1:] == (48, 48, 3)
    rng, expected, expected_names = np.random.default_rng([9, 0]), [], []  # the same scenes, drawn again
    for _ in range(6):
        deck = decks[int(rng.integers(len(decks)))]
        scene = make_scene(rng, deck)
        for box in scene.boxes:
            jittered(box, rng)
        expected += scene.classes.tolist()
        expected_names += [deck.name] * len(scene.boxes)
    assert classes.tolist() == expected and names.tolist() == expected_names and len(expected) > 6
    assert (out / "samples.png").exists()


def test_box_crops_are_refused_from_faces_naming_what_to_give():
    run = subprocess.run([sys.executable, "-m", "services.detector.cli", "corners", "synth", "--view", "box",
                          "--faces", "10", "--out", "/tmp/never"], capture_output=True, text=True)
    assert run.returncode == 2 and "give --scenes N" in run.stderr


def test_typeset_box_crops_show_an_index_in_the_middle_and_only_two_views_are_typeset(tmp_path):
    from services.detector.cornerdata import crops_view, load_corner_crops
    from services.detector.corners import VIEWS
    from services.detector.fontcorners import write_font_crops

    out = write_font_crops(tmp_path / "fonts", 40, 3, progress=False, view=BOX_VIEW)
    crops, classes, _ = load_corner_crops([out])
    assert crops_view([out]) is BOX_VIEW and crops.shape == (40, 48, 48, 3) and classes.max() < 52
    edges = np.abs(np.diff(crops.astype(np.float32).mean(3), axis=2)).mean(0)  # [48, 47]: where the ink's edges are
    frame = np.concatenate([edges[:4].ravel(), edges[-4:].ravel(), edges[:, :4].ravel(), edges[:, -4:].ravel()])
    assert edges[12:36, 12:35].mean() > 1.5 * frame.mean()  # the index in the middle, about its box
    with pytest.raises(ConfigError, match="typeset crops are of the index and box views, not face"):
        write_font_crops(tmp_path / "face", 4, 3, progress=False, view=VIEWS["face"])


def test_eval_scores_the_detector_with_its_second_stage_by_deck(tmp_path):
    import json

    write_yolo_dataset(tmp_path, 6, 77, (resolve_deck(str(SHARED_DECKS / "warwick")), resolve_deck("knoll")),
                       progress=False)
    run = subprocess.run([sys.executable, "-m", "services.detector.cli", "eval", "--data", str(tmp_path), "--model",
                          str(SHIPPED_DECKS_MODEL), "--boxes", "cards-boxes", "--json"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["box_classifier"] == str(SHIPPED_BOXES) and set(result["decks"]) == {"warwick", "knoll"}
    assert 0 < result["map50"] <= 1 and result["images"] == 6
    run = subprocess.run([sys.executable, "-m", "services.detector.cli", "eval", "--data", str(tmp_path), "--boxes",
                          str(SHIPPED_CORNERS)], capture_output=True, text=True)
    assert run.returncode == 2 and "not a classifier of detector boxes" in run.stderr


def test_the_rack_read_is_seconded_by_the_second_stage_and_a_wrong_file_is_refused_by_name():
    from dataclasses import replace

    from services.core.config import CellConfig
    from services.detector.service import RackReader
    from tests.conftest import twin_rack_photo

    config = CellConfig()
    reader = RackReader(config)  # the default reads with the shipped box classifier
    assert reader.boxes.path == SHIPPED_BOXES
    deck = resolve_deck(str(SHARED_DECKS / "warwick"))
    read = 0
    for seed in range(49, 54):
        photo, cards = twin_rack_photo(seed, deck=deck)
        reply = reader.read(photo)[0]
        assert not reply["ok"] or [c["card"] for c in reply["cards"]] == [str(c) for c in cards], seed
        read += reply["ok"]
    assert read >= 4
    with pytest.raises(ConfigError, match="not a classifier of detector boxes"):
        RackReader(replace(config, detector=replace(config.detector, boxes=str(SHIPPED_CORNERS))))
    assert RackReader(replace(config, detector=replace(config.detector, boxes="off"))).boxes is None


def _contested_slot(seed: int = 22, same_rank: bool = False):
    """A twin rack photo's candidates, slots and corner probabilities, with the detector made to
    read another card at slot 7 (``same_rank``: the true card's rank in another suit) and the corner
    classifier 0.95 sure of the true one there."""
    from services.core.cards import DETECTOR_CLASSES
    from services.core.config import CellConfig
    from services.detector.decode import Detections
    from services.detector.filters import assign_slots, in_bands
    from services.detector.service import RackReader
    from tests.conftest import twin_rack_photo

    reader = RackReader(CellConfig())
    photo, cards = twin_rack_photo(seed)
    truth = np.array([DETECTOR_CLASSES.index(str(c)) for c in cards])
    candidates = in_bands(reader.detect(photo), reader.bands)
    slots = assign_slots(candidates, reader.slot_pixels)
    rank = DETECTOR_CLASSES[truth[7]][:-1]
    other = next(c for c in range(52) if c not in truth and (DETECTOR_CLASSES[c][:-1] == rank or not same_rank))
    classes = candidates.classes.copy()
    classes[slots == 7] = other
    probs = np.eye(52, dtype=np.float32)[truth]
    probs[7] = 0.0
    probs[7, truth[7]], probs[7, other] = 0.95, 0.03
    return Detections(candidates.boxes, candidates.scores, classes), slots, probs, truth, other


def test_a_corner_read_against_the_detector_is_taken_where_the_box_classifier_seconds_it():
    from services.core.cards import DETECTOR_CLASSES
    from services.detector.corners import Seconded, arbitrate

    candidates, slots, probs, truth, other = _contested_slot()
    bars = Seconded(sure=0.45, alone=0.94, veto=0.05)
    problem = arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02)[2]  # unseconded: 0.95 is not enough alone
    assert problem == (f"slot 7: the detector read {DETECTOR_CLASSES[other]}, the corner check reads "
                       f"{DETECTOR_CLASSES[truth[7]]} (0.95 < 0.97 to read it alone)")
    seconds = np.zeros_like(probs)
    seconds[7, truth[7]] = 0.6
    cards, _, problem = arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, bars)
    assert problem is None and cards.tolist() == truth.tolist()
    seconds[7] = 0.0
    seconds[7, other] = 0.6  # the box classifier sides with the detector: no seconding
    assert "< 0.97 to read it alone)" in arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, bars)[2]
    seconds[7] = 0.0
    seconds[7, truth[7]] = 0.4  # seconded, but not surely enough
    assert "< 0.97 to read it alone)" in arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, bars)[2]
    seconds[7, truth[7]] = 0.6
    problem = arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, Seconded(0.45, 0.94, 0.02))[2]
    assert problem == (f"slot 7: the detector read {DETECTOR_CLASSES[other]}, the corner check reads "
                       f"{DETECTOR_CLASSES[truth[7]]} (0.95, seconded by the box classifier) but gives "
                       f"{DETECTOR_CLASSES[other]} 0.030 > 0.020")


def test_a_corner_read_against_the_detector_is_refused_where_the_box_classifier_reads_a_third_card():
    from services.core.cards import DETECTOR_CLASSES
    from services.detector.corners import Seconded, arbitrate

    candidates, slots, probs, truth, other = _contested_slot()
    probs[7] = 0.0
    probs[7, truth[7]] = 0.99  # sure enough to read alone, giving the detector's card nothing
    third = next(c for c in range(52) if c not in truth and c != other)
    seconds = np.zeros_like(probs)
    seconds[7, third] = 0.8
    bars = Seconded(sure=0.45, alone=0.94, veto=0.05, objects=0.7)
    problem = arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, bars)[2]
    assert problem == (f"slot 7: the detector read {DETECTOR_CLASSES[other]}, the corner check reads "
                       f"{DETECTOR_CLASSES[truth[7]]} (0.99), the box classifier {DETECTOR_CLASSES[third]} (0.80 >= 0.70)")
    seconds[7, third] = 0.6  # unsure: it does not stop the read
    cards, _, problem = arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, bars)
    assert problem is None and cards.tolist() == truth.tolist()
    seconds[7] = 0.0
    seconds[7, other] = 0.8  # on the detector's side: two against one
    assert "the box classifier" in arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, bars)[2]
    assert arbitrate(candidates, slots, probs, 0.3, 0.97, 0.02, seconds, Seconded(0.45, 0.94, 0.05))[2] is None


def test_a_corner_read_that_gives_the_detectors_rank_another_suit_needs_the_classifier_surer():
    from services.core.cards import DETECTOR_CLASSES
    from services.detector.corners import Seconded, arbitrate

    bars = Seconded(sure=0.45, alone=0.94, veto=0.05, objects=0.7)
    for same_rank in (True, False):
        candidates, slots, probs, truth, other = _contested_slot(same_rank=same_rank)
        probs[7] = 0.0
        probs[7, truth[7]] = 0.985  # over the seconded bar
        seconds = np.zeros_like(probs)
        seconds[7, truth[7]] = 0.9
        cards, _, problem = arbitrate(candidates, slots, probs, 0.5, 0.97, 0.02, seconds, bars, suit=0.99)
        if not same_rank:  # another rank: the bar of a suit does not apply
            assert problem is None and cards.tolist() == truth.tolist()
            continue
        assert problem == (f"slot 7: the detector read {DETECTOR_CLASSES[other]}, the corner check reads "
                           f"{DETECTOR_CLASSES[truth[7]]} (0.985 < 0.990 to change the suit, seconded by the box classifier)")
        probs[7, truth[7]] = 0.995
        cards, _, problem = arbitrate(candidates, slots, probs, 0.5, 0.97, 0.02, seconds, bars, suit=0.99)
        assert problem is None and cards.tolist() == truth.tolist()


def test_the_bar_of_a_suit_is_the_classifiers_own_unless_the_config_sets_one():
    from dataclasses import replace

    from services.core.config import CellConfig
    from services.detector.service import RackReader

    config = CellConfig()
    assert RackReader(config).suit_alone == 0.99  # the shipped ensemble's metadata
    assert RackReader(replace(config, detector=replace(config.detector, corners="cards-corners"))).suit_alone == 0.0
    assert RackReader(replace(config, detector=replace(config.detector, suit_alone=0.5))).suit_alone == 0.5


def _card_indices(names):
    from services.core.cards import DETECTOR_CLASSES

    return np.array([DETECTOR_CLASSES.index(n) for n in names])


def test_a_black_read_inked_as_red_as_the_photos_hearts_is_flagged():
    """Against the photo's other hearts and spades: a spade read where the ink is red is flagged;
    a black card inked black is not; nor is anything where the hearts are not redder than the
    spades (a deck whose colours the measure does not part), nor a four-colour deck's green clubs."""
    from services.detector.corners import red_black_reads

    cards = _card_indices(["QS", "2H", "4H", "2S", "5C", "10H", "3C", "KS", "6D", "7C", "8S", "9H", "JD"])
    redness = np.array([0.81, 0.78, 0.8, -0.01, -0.01, 0.78, -0.01, 0.0, 0.78, -0.4, 0.02, 0.79, np.nan])
    assert red_black_reads(cards, redness) == [0]  # the QS, left out of its own reference
    redness[0] = 0.1
    assert red_black_reads(cards, redness) == []
    assert red_black_reads(cards, np.where(np.isin(np.arange(13), [1, 2, 5, 11]), 0.1, redness)) == []
    assert red_black_reads(cards[:2], redness[:2]) == []  # no other spade to compare with


@pytest.mark.parametrize("deck", ["nicu", "warwick"])
def test_the_rank_ink_of_twin_photos_parts_red_cards_from_black_ones(deck):
    """Under the twin's random light, the ink of every red rank the reader boxes is redder than
    every black one's; and a red card there read as a spade would be flagged."""
    from services.core import optics
    from services.core.cards import DETECTOR_CLASSES
    from services.core.config import CellConfig
    from services.detector.corners import rank_redness, red_black_reads
    from services.detector.service import RackReader
    from tests.conftest import twin_rack_photo

    reader = RackReader(CellConfig())
    photo, cards = twin_rack_photo(3, deck=resolve_deck(str(SHARED_DECKS / deck)))
    photo = optics.realistic(np.random.default_rng(3), photo)
    reply, _ = reader.read(photo)
    assert reply["ok"] and [c["card"] for c in reply["cards"]] == [str(c) for c in cards]
    redness = rank_redness(photo, np.array([c["box"] for c in reply["cards"]]))
    red = np.array([str(c)[-1] in "HD" for c in cards])
    assert redness[red].min() > 0.2 > 0.1 > redness[~red].max()
    read = _card_indices([str(c) for c in cards])
    assert red_black_reads(read, redness) == []
    diamond = int(np.flatnonzero([str(c)[-1] == "D" for c in cards])[0])
    read[diamond] = next(k for k in range(52) if DETECTOR_CLASSES[k][-1] == "S" and k not in read)
    assert red_black_reads(read, redness) == [diamond]
