"""A deck the cell knows reads its rack slots a third way: each slot's upper part against the deck's
own faces, either way up; a card the nets and the detector agree on is refused where the faces
read another surely, a slot whose index no one found is read where the faces and the classifier
agree, and the faces and the detector together outvote a classifier that gives their card more than
it may give the detector's card to read its own alone. Where no index was found, the faces outvote a
classifier in doubt; where the faces match another card best, and it disputes the agreed card (it leads
it, or matches better where the two faces differ), an agreement needs the classifier sure enough to read
alone."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from services.core import optics
from services.core.cards import DETECTOR_CLASSES, parse_card
from services.core.cell import Geometry
from services.core.config import CellConfig
from services.core.decks import Deck, DeckError, Face, resolve_deck
from services.detector.faces import (SECONDING_LEAD, SURE_LEAD, WIDE_SEARCH_PX, FaceReader, FaceReads, _contrast, paper_level,
                                     paper_levels, washed)
from services.detector.service import RackReader
from tests.conftest import corner_read_parts, twin_rack_photo


def _lit_photo(seed: int, deck: Deck):
    photo, cards = twin_rack_photo(seed, nudge=(3, -2, 0, 0, 0, 0), deck=deck)
    return optics.realistic(np.random.default_rng(seed), photo), np.array([DETECTOR_CLASSES.index(str(c)) for c in cards])


def _turned_over(deck: Deck) -> Deck:
    """The deck with every face upside down, as an enrolment may turn a face whose index is printed
    in opposite corners (the index box stays top-left: the other corner's)."""
    faces = {card: Face(face.image[::-1, ::-1].copy(), face.alpha[::-1, ::-1].copy(), face.boxes)
             for card, face in deck.faces.items()}
    return replace(deck, faces=faces)


def test_a_decks_own_faces_read_each_slot_of_a_lit_rack_photo_either_way_up():
    config = CellConfig()
    deck = resolve_deck("knoll")
    for faces in (deck, _turned_over(deck)):
        reader = FaceReader(faces, Geometry(config.cell), config.camera.intrinsics)
        for seed in (31, 32):
            photo, truth = _lit_photo(seed, deck)
            boxes = reader.index_pixels, np.arange(13)  # boxes where the deck's indices should be
            offsets, search = reader.offsets(*boxes)
            assert [reader.read(photo, offsets[s], s, search[s])[0] for s in range(13)] == truth.tolist()
            reads = reader.reads(photo, *boxes)
            assert reads.best.tolist() == truth.tolist()
            for read in (reads.sure, reads.seconding):  # where they are sure enough, they are right
                assert (read >= 0).sum() >= 7 and read[read >= 0].tolist() == truth[read >= 0].tolist()
            assert set(np.flatnonzero(reads.sure >= 0)) <= set(np.flatnonzero(reads.seconding >= 0))
            # no boxes at all: each face looked for more widely about the geometry's place
            offsets, search = reader.offsets(np.zeros((0, 2)), np.zeros(0, int))
            assert set(search) == {WIDE_SEARCH_PX}
            assert [reader.read(photo, offsets[s], s, search[s])[0] for s in range(13)] == truth.tolist()


def test_the_pairwise_contrast_tells_a_club_from_a_spade_more_surely_than_the_whole_faces_do():
    config = CellConfig()
    reader = FaceReader(resolve_deck("knoll"), Geometry(config.cell), config.camera.intrinsics)
    shape = (*reader.part_hw, 3)
    club, spade = (reader.parts[2 * DETECTOR_CLASSES.index(card)].reshape(shape) for card in ("2C", "2S"))
    rng = np.random.default_rng(0)
    for noise in (1.0, 3.0):  # the club's face under noise as strong as it, and three times as strong
        seen = club + rng.normal(0, noise * club.std(), club.shape).astype(np.float32)
        lead = float(((seen * club).sum() - (seen * spade).sum()) / np.linalg.norm(seen - seen.mean((0, 1))))
        contrast = _contrast(seen, club, seen, spade)
        assert contrast > 1.5 * lead > 0 and _contrast(seen, spade, seen, club) == pytest.approx(-contrast)


def _a_two_that_is_a_three_without_its_middle_pip(deck: Deck) -> Deck:
    """``deck`` with its 2D's face the 3D's, the middle pip painted over with the paper: two faces that
    differ only where a highlight over the card's centre would hide."""
    three = deck.face(parse_card("3D"))
    image = three.image.copy()
    h, w = image.shape[:2]
    ink = ((image.min(-1) < 200) & (three.alpha > 0)).astype(np.uint8)
    _, labels, _, centroids = cv2.connectedComponentsWithStats(ink)
    middle = 1 + np.linalg.norm(centroids[1:] - (w / 2, h / 2), axis=1).argmin()
    pip = cv2.dilate((labels == middle).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    image[pip] = np.median(image[(ink == 0) & (three.alpha > 0)], axis=0)
    return replace(deck, faces={**deck.faces, parse_card("2D"): replace(three, image=image)})


def _a_queen_of_spades_that_is_the_queen_of_clubs_but_for_its_indices(deck: Deck) -> Deck:
    """``deck`` with its QS's face the QC's, the QS's own indices pasted over the QC's: two faces that
    differ only in two small suit signs, as a nicu QC and QS differ in little more than their colours."""
    club, spade = deck.face(parse_card("QC")), deck.face(parse_card("QS"))
    image = club.image.copy()
    for x1, y1, x2, y2 in (tuple(map(int, box)) for box in spade.boxes):
        image[y1:y2, x1:x2] = spade.image[y1:y2, x1:x2]
    return replace(deck, faces={**deck.faces, parse_card("QS"): replace(club, image=image, boxes=spade.boxes)})


def test_the_faces_best_disputes_another_card_only_where_it_leads_or_matches_better_where_the_two_differ():
    config = CellConfig()
    deck = _a_queen_of_spades_that_is_the_queen_of_clubs_but_for_its_indices(resolve_deck("knoll"))
    reader = FaceReader(deck, Geometry(config.cell), config.camera.intrinsics)
    for seed, queen, other in ((32, "QC", "QS"), (43, "QS", "QC")):
        photo, truth = _lit_photo(seed, deck)
        slot = int(np.flatnonzero(truth == DETECTOR_CLASSES.index(queen))[0])
        offsets, search = reader.offsets(reader.index_pixels, np.arange(13))
        crop = reader.crop(photo, offsets[slot], slot, search[slot])
        windows, seen, correlation = reader._correlations(crop, washed(crop, paper_level(crop)))
        scores = correlation.max(0).reshape(-1, 2).max(1)
        best, rival = truth[slot], DETECTOR_CLASSES.index(other)
        assert scores.argmax() == best and scores[best] - scores[rival] < SECONDING_LEAD  # the whole faces barely tell
        assert reader._disputes(windows, seen, correlation, scores, best, rival)  # the suit signs do
        assert not reader._disputes(windows, seen, correlation, scores, rival, best)  # a best so led would not
        boxes = reader.index_pixels, np.arange(13)
        assert not reader.reads(photo, *boxes, against=truth).disputed.any()
        misread = truth.copy()
        misread[slot] = rival
        reads = reader.reads(photo, *boxes, against=misread)
        assert np.flatnonzero(reads.disputed).tolist() == [slot] and reads.best[slot] == best


def test_a_highlight_over_a_threes_middle_pip_leaves_the_faces_unsure_where_they_read_a_two_before():
    """A lamp's highlight washes a pip out: matched over the whole crop, a 3D whose middle pip it hides
    is a 2D (here a 2D that is that 3D without it), surely; matched over the pixels it left, the faces
    see that the 2D differs from the 3D only where they cannot look, and read neither surely; the whole
    crop's sure 2D is kept as an objection to a 3D read by the others."""
    from sim.photos import nudged_camera
    from sim.twin import Twin

    config = CellConfig()
    deck = _a_two_that_is_a_three_without_its_middle_pip(resolve_deck("knoll"))
    cards = [parse_card(c) for c in ("AS", "KH", "QC", "JD", "3D", "9S", "8H", "7C", "6D", "5S", "4H", "10C", "2H")]
    twin = Twin(config)
    try:
        twin.deal(cards=cards, deck=deck)
        twin.fill_rack(cards)
        photo = twin.render(nudged_camera(twin.geometry, [0] * 6))
        reader = FaceReader(deck, twin.geometry, config.camera.intrinsics)
        middle = twin.geometry.slot_index_pixels(config.camera.intrinsics, (0.0, 0.0))[4]  # the card's centre
    finally:
        twin.close()
    boxes = reader.index_pixels, np.arange(13)
    three, two = DETECTOR_CLASSES.index("3D"), DETECTOR_CLASSES.index("2D")
    assert reader.reads(photo, *boxes).sure[4] == three  # the middle pip in sight tells them apart
    truth = np.array([DETECTOR_CLASSES.index(str(c)) for c in cards])
    for axes in ((25, 15), (50, 25)):
        lit = optics.highlight(photo, tuple(int(v) for v in middle), axes, 0.0, 1.0)
        offsets, search = reader.offsets(*boxes)
        crop = reader.crop(lit, offsets[4], 4, search[4])
        assert washed(crop, paper_level(crop)).mean() > 0.05
        everywhere = reader.read_crop(crop, 255.0)  # a paper this bright: nothing washed, the whole crop matched
        assert everywhere[0] == two and everywhere[1] >= SURE_LEAD
        reads = reader.reads(lit, *boxes)
        assert reads.best[4] in (three, two) and reads.sure[4] == -1 and reads.seconding[4] == -1
        assert reads.objecting[4] == two  # no read, but a 3D read by the others is refused: the whole crop says 2D
        sure = reads.sure >= 0  # the other slots, some under the highlight's edge: sure only where right
        assert sure.sum() >= 10 and reads.sure[sure].tolist() == truth[sure].tolist()


def test_the_paper_of_a_slot_a_highlight_covers_is_the_racks_plane_and_only_what_outshines_it_is_washed():
    places = np.array([[100 + 80 * (k % 7), 300 + 200 * (k // 7)] for k in range(13)], float)
    plane = 120 + 0.05 * places[:, 0] - 0.02 * places[:, 1]  # the lamp's fall-off across the rack
    levels = plane.copy()
    levels[5], levels[9] = 250.0, plane[9] - 30  # a highlight over most of slot 5; slot 9's paper in shadow
    papers = paper_levels(levels, places)
    assert papers[5] == pytest.approx(plane[5], abs=0.5) and papers[9] == levels[9]
    assert np.allclose(np.delete(papers, [5, 9]), np.delete(plane, [5, 9]), atol=0.5)
    crop = np.full((40, 60, 3), 150, np.uint8)
    crop[5:15, 5:15] = 30  # ink
    crop[20:30, 30:40] = (235, 240, 245)  # the highlight
    spot = washed(crop, 150.0)
    assert spot[20:30, 30:40].all() and spot[19, 29] and not spot[:15].any() and spot.mean() < 0.1
    assert not washed(crop, 215.0).any()  # as bright as a well-lit paper: no highlight


def test_the_faces_refuse_a_sure_agreement_on_another_card_read_an_index_the_detector_did_not_find_and_side_with_one_reader():
    from services.detector.corners import FACES_OVER_DOUBT, arbitrate
    from services.detector.decode import Detections

    reader = RackReader(CellConfig())
    photo, truth = _lit_photo(33, resolve_deck("knoll"))
    candidates, slots, probs = corner_read_parts(reader, photo)
    unsure = np.full(13, -1)
    sure, seconding, none = FaceReads(truth, truth, truth), FaceReads(truth, unsure, truth), FaceReads(truth, unsure, unsure)
    assert arbitrate(candidates, slots, probs, 0.5)[2] is None
    assert arbitrate(candidates, slots, probs, 0.5, faces=none)[0].tolist() == truth.tolist()
    cards, _, problem = arbitrate(candidates, slots, probs, 0.5, faces=sure)
    assert problem is None and cards.tolist() == truth.tolist()
    other = truth.copy()
    other[4] = next(c for c in range(52) if c not in truth)
    refused = (f"slot 4: the deck's own faces read {DETECTOR_CLASSES[other[4]]}, the corner check reads "
               f"{DETECTOR_CLASSES[truth[4]]} ({probs[4, truth[4]]:.2f})")
    assert arbitrate(candidates, slots, probs, 0.5, faces=FaceReads(other, other, other))[2] == refused
    assert arbitrate(candidates, slots, probs, 0.5, faces=FaceReads(other, unsure, other))[2] is None  # less sure: no veto
    # sure of another card over the whole crop, where a highlight left them unsure over the rest: a veto too
    assert arbitrate(candidates, slots, probs, 0.5, faces=FaceReads(truth, unsure, unsure, other))[2] == refused
    assert arbitrate(candidates, slots, probs, 0.5, faces=FaceReads(truth, unsure, unsure, unsure))[2] is None
    # ... but a classifier that agrees with the detector less surely than it may read alone is refused
    # where the faces match another card best
    unsure_agreement = probs.copy()
    unsure_agreement[4] = 0.1 / 51
    unsure_agreement[4, truth[4]] = 0.9
    assert arbitrate(candidates, slots, unsure_agreement, 0.5, alone=0.85, faces=FaceReads(other, unsure, unsure))[2] is None
    assert arbitrate(candidates, slots, unsure_agreement, 0.5, alone=0.97, faces=FaceReads(other, unsure, unsure))[2] == (
        f"slot 4: the detector and the corner check read {DETECTOR_CLASSES[truth[4]]} (0.90 < 0.97 to read it alone), "
        f"the deck's own faces match {DETECTOR_CLASSES[other[4]]} best")
    assert arbitrate(candidates, slots, unsure_agreement, 0.5, alone=0.97, faces=FaceReads(truth, unsure, unsure))[2] is None
    # ... unless their best does not dispute the classifier's card (it barely leads, and matches worse where the two differ)
    undisputed = FaceReads(other, unsure, unsure, None, np.zeros(13, bool))
    assert arbitrate(candidates, slots, unsure_agreement, 0.5, alone=0.97, faces=undisputed)[2] is None
    assert arbitrate(candidates, slots, unsure_agreement, 0.5, alone=0.97, faces=replace(undisputed, disputed=other != truth))[2] == (
        arbitrate(candidates, slots, unsure_agreement, 0.5, alone=0.97, faces=FaceReads(other, unsure, unsure))[2])
    seen = np.flatnonzero(slots != 3)  # the detector found no index at slot 3
    unseen = candidates.take(seen), slots[seen], probs, 0.5
    assert arbitrate(*unseen)[2] == "slot 3: no corner index found"
    assert arbitrate(*unseen, faces=none)[2] == "slot 3: no corner index found"
    for faces in (sure, seconding):
        cards, boxes, problem = arbitrate(*unseen, faces=faces)
        assert problem is None and cards.tolist() == truth.tolist() and boxes[3] == -1
    # where the detector found no index, the faces, sure or at their bar to second a reader, read their
    # card against a classifier in doubt (giving it more than veto); sure faces also against one less
    # sure of its own card than FACES_OVER_DOUBT, and never against one surer, however short of its bar
    # to read alone (sure faces read a bellot 10S as 8S against one at 0.79)
    elsewhere = truth.copy()
    elsewhere[3] = other[4]
    doubt = probs.copy()
    doubt[3] = 0.01 / 50
    doubt[3, truth[3]], doubt[3, elsewhere[3]] = 0.6, 0.39
    for faces in (FaceReads(elsewhere, elsewhere, elsewhere), FaceReads(elsewhere, unsure, elsewhere)):
        cards, boxes, problem = arbitrate(*unseen[:2], doubt, 0.5, veto=0.02, alone=0.97, faces=faces)
        assert problem is None and cards.tolist() == elsewhere.tolist() and boxes[3] == -1
    cards, boxes, problem = arbitrate(*unseen[:2], doubt, 0.5, veto=0.5, alone=0.97, faces=FaceReads(elsewhere, elsewhere, elsewhere))
    assert FACES_OVER_DOUBT > 0.6 and problem is None and cards.tolist() == elsewhere.tolist() and boxes[3] == -1
    its_own = doubt.copy()
    its_own[3, truth[3]], its_own[3, elsewhere[3]] = 0.8, 0.19
    assert FACES_OVER_DOUBT < 0.79
    assert arbitrate(*unseen[:2], its_own, 0.5, veto=0.5, alone=0.97, faces=FaceReads(elsewhere, elsewhere, elsewhere))[2] == (
        f"slot 3: the deck's own faces read {DETECTOR_CLASSES[elsewhere[3]]}, the corner check reads "
        f"{DETECTOR_CLASSES[truth[3]]} (0.80)")
    assert arbitrate(*unseen[:2], doubt, 0.5, veto=0.5, alone=0.97, faces=FaceReads(elsewhere, unsure, elsewhere))[2] == (
        "slot 3: no corner index found")
    cards, _, problem = arbitrate(*unseen[:2], doubt, 0.5, veto=0.5, alone=0.5, faces=FaceReads(elsewhere, unsure, elsewhere))
    assert problem is None and cards.tolist() == truth.tolist()  # the classifier reads its own card where sure enough alone
    # the detector reads another card at slot 4 and the faces second it: they outvote the classifier
    # only where it gives that card more than it may give the detector's card to read its own alone
    misread = candidates.classes.copy()
    misread[slots == 4] = other[4]
    contested = Detections(candidates.boxes, candidates.scores, misread), slots
    assert arbitrate(*contested, probs, 0.5)[2].startswith(f"slot 4: the detector read {DETECTOR_CLASSES[other[4]]}")
    assert arbitrate(*contested, probs, 0.5, faces=FaceReads(other, other, other))[2] == refused
    doubting = probs.copy()  # the classifier at slot 4: its card 0.6, the detector's 0.39
    doubting[4] = 0.01 / 50
    doubting[4, truth[4]], doubting[4, other[4]] = 0.6, 0.39
    veto = dict(veto=0.02)
    assert arbitrate(*contested, probs, 0.5, **veto, faces=FaceReads(other, unsure, other))[2].startswith("slot 4: the detector read")
    cards, _, problem = arbitrate(*contested, doubting, 0.5, **veto, faces=FaceReads(other, unsure, other))
    assert problem is None and cards.tolist() == other.tolist()
    assert arbitrate(*contested, doubting, 0.5, veto=0.5, faces=FaceReads(other, unsure, other))[2].startswith("slot 4: the detector read")
    # the classifier sure enough to read its card against the detector: only where the detector's card
    # or the faces' best, however unsure, shares its rank or its suit
    alone = dict(alone=0.85, veto=1.0)
    name = DETECTOR_CLASSES[truth[4]]
    unlike = [DETECTOR_CLASSES.index(c) for c in DETECTOR_CLASSES if c[:-1] != name[:-1] and c[-1] != name[-1]]
    contested = Detections(candidates.boxes, candidates.scores, np.where(slots == 4, unlike[0], candidates.classes)), slots
    same_suit = next(DETECTOR_CLASSES.index(c) for c in DETECTOR_CLASSES if c != name and c[-1] == name[-1])
    for best in (truth[4], same_suit):
        faces = FaceReads(np.where(np.arange(13) == 4, best, truth), unsure, unsure)
        cards, _, problem = arbitrate(*contested, probs, 0.5, **alone, faces=faces)
        assert problem is None and cards.tolist() == truth.tolist()
    third = unlike[-1]  # another card of neither its rank nor its suit
    faces = FaceReads(np.where(np.arange(13) == 4, third, truth), unsure, unsure)
    assert arbitrate(*contested, probs, 0.5, **alone, faces=faces)[2] == (
        f"slot 4: the detector read {DETECTOR_CLASSES[unlike[0]]}, the corner check reads {name} ({probs[4, truth[4]]:.2f}), "
        f"the deck's own faces match {DETECTOR_CLASSES[third]} best: no two agree on its rank or suit")


def test_a_cell_configured_with_its_deck_reads_with_its_faces_and_a_bad_deck_folder_is_refused_by_name(tmp_path):
    knoll = resolve_deck("knoll")
    config = CellConfig()
    reader = RackReader(replace(config, detector=replace(config.detector, deck=knoll.source)))
    assert reader.faces is not None and reader.faces.deck.source == knoll.source
    photo, truth = _lit_photo(34, knoll)
    reply, _ = reader.read(photo)
    assert reply["ok"], reply["problem"]
    assert [c["card"] for c in reply["cards"]] == [DETECTOR_CLASSES[c] for c in truth]
    with pytest.raises(DeckError, match=str(tmp_path / "nowhere")):
        RackReader(replace(config, detector=replace(config.detector, deck=str(tmp_path / "nowhere"))))
