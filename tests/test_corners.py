"""The second look: each rack slot's corner crop, read by the corner classifier, decides its card:
alone where it is sure, else only confirming the detector's card."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.core.cards import DETECTOR_CLASSES, parse_card
from services.core.config import CellConfig
from services.core.decks import resolve_deck
from services.core.errors import ConfigError
from services.detector.corners import ALONE, INDEX_VIEW, SHIPPED_CORNERS, SHIPPED_ENSEMBLE, VIEWS, CornerClassifier
from services.detector.filters import assign_slots
from services.detector.service import RackReader
from tests.conftest import corner_read_parts, twin_rack_photo


def test_the_corner_crops_of_a_twin_rack_photo_read_its_13_cards():
    config = CellConfig()
    photo, cards = twin_rack_photo(21, nudge=(4, -4, 0, 0, 0, 0))
    cards = [str(c) for c in cards]
    reply, _ = RackReader(config).read(photo)
    assert reply["ok"], reply["problem"]
    assert [c["corner"]["card"] for c in reply["cards"]] == cards == [c["card"] for c in reply["cards"]]


def test_the_corner_check_reads_each_slot_alone_or_with_the_detectors_own_card_and_names_what_is_wrong():
    from services.detector.corners import arbitrate
    from services.detector.decode import Detections

    config = CellConfig()
    reader = RackReader(config)
    photo, cards = twin_rack_photo(22)
    truth = np.array([DETECTOR_CLASSES.index(str(c)) for c in cards])
    candidates, slots, probs = corner_read_parts(reader, photo)
    cards_read, boxes, problem = arbitrate(candidates, slots, probs, 0.5)
    assert problem is None and cards_read.tolist() == candidates.classes[boxes].tolist() == truth.tolist()

    misread = candidates.classes.copy()
    other = next(c for c in range(52) if c not in truth)
    misread[(slots == 7) & (misread == truth[7])] = other  # the detector saw another card at slot 7
    wrong = Detections(candidates.boxes, candidates.scores, misread)
    problem = arbitrate(wrong, slots, probs, 0.5)[2]
    assert problem.startswith(f"slot 7: the detector read {DETECTOR_CLASSES[other]}, the corner check reads {cards[7]}")
    seven = np.flatnonzero(slots == 7)[:1]  # the card proposed there too, but not as the detector's best
    under = Detections(np.concatenate([wrong.boxes, wrong.boxes[seven]]), np.concatenate([wrong.scores, wrong.scores[seven] / 2]),
                       np.concatenate([misread, truth[7:8]]))
    problem = arbitrate(under, np.concatenate([slots, [7]]), probs, 0.5)[2]
    assert problem.startswith(f"slot 7: the detector read {DETECTOR_CLASSES[other]}")
    # a classifier sure enough reads the slot alone, in the box the detector drew there
    sure_of_7 = min(float(probs[7].max()), 0.999)  # (alone 1: never alone)
    cards_read, boxes, problem = arbitrate(wrong, slots, probs, 0.5, alone=sure_of_7)
    assert problem is None and cards_read[7] == truth[7] and slots[boxes[7]] == 7 and misread[boxes[7]] == other
    assert arbitrate(wrong, slots, probs, 0.5, alone=sure_of_7 + 1e-3)[2].startswith("slot 7: the detector read")
    # ... unless it gives the detector's card more than the veto
    given = float(probs[7, other])
    assert arbitrate(wrong, slots, probs, 0.5, alone=sure_of_7, veto=given)[2] is None
    assert arbitrate(wrong, slots, probs, 0.5, alone=sure_of_7, veto=given - 1e-6)[2] == (
        f"slot 7: the detector read {DETECTOR_CLASSES[other]}, the corner check reads {cards[7]} "
        f"({probs[7].max():.2f}) but gives {DETECTOR_CLASSES[other]} {given:.3f} > {given - 1e-6:.3f}")
    empty = np.flatnonzero(slots != 3)  # no index found at a corner: read only by a classifier sure enough alone
    unseen = candidates.take(empty), slots[empty], probs, 0.5
    assert arbitrate(*unseen)[2] == "slot 3: no corner index found"
    assert arbitrate(*unseen, alone=float(probs[3].max()) + 1e-3)[2] == "slot 3: no corner index found"
    cards_read, boxes, problem = arbitrate(*unseen, alone=min(float(probs[3].max()), 0.999))
    assert problem is None and cards_read.tolist() == truth.tolist() and boxes[3] == -1 and (boxes >= 0).sum() == 12
    few = np.flatnonzero(slots >= 7)  # indices found in 6 slots only: the crops are not registered enough
    assert arbitrate(candidates.take(few), slots[few], probs, 0.5, alone=0.0)[2] == "slot 0: no corner index found"
    assert arbitrate(candidates, slots, probs, 1.01)[2].startswith("slot 0: the corner check is unsure")
    twice = probs.copy()
    twice[2] = probs[5]
    both = candidates.take(np.concatenate([np.arange(len(candidates)), np.flatnonzero(slots == 5)]))
    both.scores[len(candidates):] = 1.0  # the detector's best at slot 2 is slot 5's card too
    problem = arbitrate(both, np.concatenate([slots, np.full((slots == 5).sum(), 2)]), twice, 0.5)[2]
    assert problem == f"{cards[5]} read in slots 2 and 5"


def test_a_rack_with_an_empty_slot_is_refused_naming_it_and_an_index_the_detector_missed_is_read_in_its_crop():
    config = CellConfig()
    reader = RackReader(config)
    photo, cards = twin_rack_photo(24, racked=12)
    reply, _ = reader.read(photo)
    assert not reply["ok"] and reply["problem"].startswith("slot 12: ")
    photo, cards = twin_rack_photo(24)
    dets = reader.detect(photo)
    box = assign_slots(dets, reader.slot_pixels) == 12
    blind = RackReader(config)
    blind.detect = lambda image: dets.take(~box)  # the detector found no index at slot 12
    reply, _ = blind.read(photo)
    assert reply["ok"], reply["problem"]
    assert [c["card"] for c in reply["cards"]] == [str(c) for c in cards]
    x1, y1, x2, y2 = reply["cards"][12]["box"]
    cx, cy = reader.slot_pixels[12]
    assert x1 < cx < x2 and y1 < cy < y2


def test_the_check_can_be_turned_off_and_a_wrong_file_is_refused_by_name(tmp_path):
    config = CellConfig()
    photo, cards = twin_rack_photo(23)
    off = RackReader(replace(config, detector=replace(config.detector, corners="off")))
    reply, _ = off.read(photo)
    assert reply["ok"] and all("corner" not in c for c in reply["cards"])
    from services.detector.inference import SHIPPED_RACK_MODEL

    with pytest.raises(ConfigError, match="not a card-corner classifier"):
        CornerClassifier(SHIPPED_RACK_MODEL)  # a detector is not a classifier
    with pytest.raises(ConfigError, match="not found"):
        CornerClassifier(tmp_path / "none.onnx")
    from services.detector.inference import Model

    for load in (CornerClassifier, Model):  # a name the file system refuses is named, never an internal error
        with pytest.raises(ConfigError, match="File name too long"):
            load("m" * 5000 + ".onnx")


def test_a_classifier_whose_cards_are_not_a_product_of_its_nets_is_refused_by_name(tmp_path):
    """The classifier is cut per view at the product of its nets' probabilities; a graph
    answering ``cards`` some other way cannot be cut, and says so when it is loaded."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from services.detector.train import write_metadata

    weights = numpy_helper.from_array(np.full((3, 52), 0.1, np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("GlobalAveragePool", ["index"], ["pooled"]), helper.make_node("Flatten", ["pooled"], ["flat"]),
         helper.make_node("MatMul", ["flat", "w"], ["logits"]), helper.make_node("Softmax", ["logits"], ["cards"])],
        "softmax", [helper.make_tensor_value_info("index", TensorProto.FLOAT, ["n", 3, 72, 48])],
        [helper.make_tensor_value_info("cards", TensorProto.FLOAT, ["n", 52])], [weights])
    path = tmp_path / "softmax.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    write_metadata(path, {"task": "card-corners", "view": "index"})
    with pytest.raises(ConfigError, match="softmax.onnx: cards is not the normalised product of its nets' card probabilities"):
        CornerClassifier(path)


@pytest.mark.parametrize("path", [SHIPPED_CORNERS, SHIPPED_ENSEMBLE], ids=lambda p: p.stem)
def test_the_shipped_classifiers_read_any_number_of_crops_in_both_runtimes(path):
    rng = np.random.default_rng(0)
    crops = [rng.integers(0, 255, (5, *v.size_px[::-1], 3), dtype=np.uint8) for v in CornerClassifier(path).views]
    a = CornerClassifier(path, "opencv").probabilities(crops)
    b = CornerClassifier(path, "onnxruntime").probabilities(crops)
    assert a.shape == (5, 52) and np.allclose(a.sum(1), 1, atol=1e-4) and np.allclose(a, b, atol=1e-4)


def test_crops_are_written_in_whole_parts_and_a_stopped_run_goes_on_after_them(tmp_path):
    from services.detector.cornerdata import PART_PHOTOS, load_corner_crops, write_corner_crops, write_face_crops

    deck = (resolve_deck("knoll"),)
    out = write_corner_crops({INDEX_VIEW: tmp_path / "crops"}, 2, 5, deck, progress=False)[INDEX_VIEW]
    first = (out / "part-0000.npz").read_bytes()
    (out / "part-0001.tmp.npz").write_bytes(first[:100])  # a part a stopped run left half-written
    assert load_corner_crops([out])[0].shape[0] == 26  # neither read nor counted as written
    write_corner_crops({INDEX_VIEW: out}, PART_PHOTOS + 1, 5, deck, progress=False)  # part 0 kept, part 1 added
    assert (out / "part-0000.npz").read_bytes() == first and (out / "part-0001.npz").exists()
    crops, classes, decks = load_corner_crops([out])
    assert crops.shape == (26 + 13, INDEX_VIEW.size_px[1], INDEX_VIEW.size_px[0], 3) and set(decks) == {"knoll"}
    assert (out / "samples.png").exists() and not list(out.glob("*.tmp.npz"))
    both = write_corner_crops({INDEX_VIEW: tmp_path / "i", VIEWS["face"]: tmp_path / "f"}, 2, 5, deck, progress=False)
    (index_crops, index_classes, _), (face_crops, face_classes, _) = (load_corner_crops([p]) for p in both.values())
    assert np.array_equal(index_crops, crops[:26]) and np.array_equal(index_classes, face_classes)  # one render, both views
    assert face_crops.shape == (26, VIEWS["face"].size_px[1], VIEWS["face"].size_px[0], 3)
    faces = write_face_crops(tmp_path / "faces", 40, 1, deck, progress=False)
    crops, classes, _ = load_corner_crops([faces])
    assert crops.shape[0] == 40 and classes.max() < 52


def test_crops_of_the_card_face_view_show_the_upper_half_and_views_are_never_mixed(tmp_path):
    from services.detector.cornerdata import crops_view, face_crop, load_corner_crops, write_face_crops

    deck = resolve_deck("knoll")
    crop = face_crop(deck.faces[next(iter(deck.faces))], np.random.default_rng(2), VIEWS["face"])
    assert crop.shape == (60, 80, 3)
    bright = crop.mean(2) > 120  # the card's white face fills the middle; the rack's dark back shows at the sides
    assert bright[10:50, 20:60].mean() > 0.6 and bright[:, :2].mean() < 0.5
    index = write_face_crops(tmp_path / "index", 8, 1, (deck,), progress=False)
    faces = write_face_crops(tmp_path / "face", 8, 1, (deck,), progress=False, view=VIEWS["face"])
    assert crops_view([index]) == INDEX_VIEW and crops_view([faces]).name == "face"
    with pytest.raises(ConfigError, match="several views: index .*face"):
        load_corner_crops([index, faces])


def test_typeset_indices_are_inked_as_their_suits_inside_their_box_and_written_with_their_cards(tmp_path):
    from services.detector.cornerdata import load_corner_crops
    from services.detector.fontcorners import font_families, font_files, suit_fonts, typeset_corner, write_font_crops

    files = tuple(font_files())
    fonts, signs = font_families(files), suit_fonts(files)
    assert signs, "no installed font draws the four suit signs"
    rng = np.random.default_rng(4)
    for card in ("10H", "QD", "AS", "7C", "KH", "2S") * 4:
        image, alpha, (x1, y1, x2, y2) = typeset_corner(card, fonts, signs, rng)
        index = image[int(y1):int(np.ceil(y2)), int(x1):int(np.ceil(x2))].astype(int)
        ink = index[index.max(2) - index.min(2) > 60] if card[-1] in "HD" else index[index.max(2) < 110]
        assert len(ink) > 0.08 * index[..., 0].size, card  # the box holds the index's ink
        redness = (ink[:, 2] - ink[:, :2].max(1)).mean()
        # red ink is R 160-240 over G, B up to 70, less at a thin glyph's antialiased edge: 86-190 over
        # 360 red indices of 30 seeds (one font set: a bar of 100 failed a thin 10H at 98.9); black within 1.3
        assert (redness > 60) if card[-1] in "HD" else (abs(redness) < 15), (card, redness)
        assert alpha[0, 0] < 128 and alpha[int(y2), int(x2)] == 255  # a rounded card corner, the index on the card
    out = write_font_crops(tmp_path / "typeset", 30, 9, progress=False)
    crops, classes, decks = load_corner_crops([out])
    again, _, _ = load_corner_crops([write_font_crops(tmp_path / "again", 30, 9, progress=False)])
    assert crops.shape == (30, INDEX_VIEW.size_px[1], INDEX_VIEW.size_px[0], 3) and np.array_equal(crops, again)
    assert classes.max() < 52 and set(decks) == {"typeset"} and (out / "samples.png").exists()


def test_typeset_ranks_come_from_fonts_that_draw_them_picked_family_first_and_suits_from_fonts_that_draw_them_right():
    from services.detector.fontcorners import font_families, suit_fonts

    dingbats = tuple(Path("/usr/share/fonts").rglob("D050000L.otf"))  # fonts-urw-base35: no letters, only signs
    nimbus = tuple(sorted(Path("/usr/share/fonts").rglob("NimbusSans-*.otf")))
    assert dingbats and len(nimbus) == 4
    assert font_families(nimbus) == (nimbus,)
    with pytest.raises(ConfigError, match="none of the 1 fonts draws the 13 ranks"):
        font_families(dingbats)
    free_serif = tuple(sorted(Path("/usr/share/fonts").rglob("FreeSerif*.ttf")))  # fonts-freefont-ttf
    assert [p.name for p in suit_fonts(free_serif)] == ["FreeSerif.ttf", "FreeSerifItalic.ttf"]  # Bold swaps spade and club


def test_no_fonts_is_refused_naming_where_they_were_looked_for(tmp_path):
    from services.detector.fontcorners import font_files

    with pytest.raises(ConfigError, match=str(tmp_path)):
        font_files((str(tmp_path),))


def test_a_short_training_run_learns_writes_its_curves_combines_with_another_view_and_resumes(tmp_path):
    from services.detector.cornerdata import write_face_crops
    from services.detector.cornertrain import (CornerNet, CornerSettings, combine_corners, corner_nets, export_corners,
                                               resume_corner_settings, train_corners)

    face = VIEWS["face"]
    data = write_face_crops(tmp_path / "faces", 256, 3, (resolve_deck("classic"),), progress=False, view=face)
    settings = CornerSettings(train=[str(data)], val=[str(data)], out=str(tmp_path / "run"), epochs=3, batch=32, lr=3e-3)
    first = train_corners(settings, log=lambda *_: None)
    assert first["history"][-1]["loss"] < first["history"][0]["loss"]
    for name in ("last.pt", "training.png", "log.csv", "cards-corners.onnx"):
        assert (tmp_path / "run" / name).exists()
    trained = CornerClassifier(first["onnx"])  # it reads the view it was trained on
    assert trained.views == [face] and trained.probabilities(np.zeros((1, 60, 80, 3), np.uint8)).shape == (1, 52)
    index = CornerNet()
    index.load_state_dict(corner_nets(SHIPPED_CORNERS)["index"][0])  # the shipped classifier's first index net alone
    index_only = export_corners({"index": [index]}, tmp_path / "index.onnx")
    combined = CornerClassifier(combine_corners([index_only, first["onnx"]], tmp_path / "both.onnx"))
    assert combined.views == [INDEX_VIEW, face]
    rng = np.random.default_rng(1)
    crops = [rng.integers(0, 255, (4, *v.size_px[::-1], 3), dtype=np.uint8) for v in combined.views]
    # the product of the two, the face net's ranks counting face.rank_weight
    cards = [parse_card(c) for c in DETECTOR_CLASSES]
    by_rank, by_suit = (np.array([[getattr(c, key) == v for v in sorted({getattr(c, key) for c in cards})] for c in cards], float)
                        for key in ("rank", "suit"))
    seen = trained.probabilities(crops[1])  # P(rank) x P(suit): the marginals give each back
    tempered = ((seen @ by_rank) ** face.rank_weight) @ by_rank.T * ((seen @ by_suit) @ by_suit.T)
    product = CornerClassifier(index_only).probabilities(crops[0]) * tempered
    assert face.rank_weight < 1
    assert np.allclose(combined.probabilities(crops), product / product.sum(1, keepdims=True), atol=1e-4)
    with pytest.raises(ConfigError, match="a net of the face view met twice"):
        combine_corners([first["onnx"], first["onnx"]], tmp_path / "twice.onnx")
    import torch

    torch.manual_seed(5)
    other = export_corners({"index": [CornerNet(12)]}, tmp_path / "other.onnx")  # another net of the index view
    ensemble = CornerClassifier(combine_corners([index_only, other, first["onnx"]], tmp_path / "ensemble.onnx", alone=0.97,
                                                suit=0.99))
    assert ensemble.views == [INDEX_VIEW, face] and ensemble.nets == {"index": 2, "face": 1}
    # the surer product of more nets carries its own bar for reading against the detector; the config can still set one
    assert ensemble.alone == 0.97 and combined.alone == ALONE and ensemble.suit == 0.99 and combined.suit == 0.0
    config = CellConfig()
    assert RackReader(config, corners=ensemble).corner_alone == 0.97
    assert RackReader(replace(config, detector=replace(config.detector, corner_alone=0.9)), corners=ensemble).corner_alone == 0.9
    with pytest.raises(ConfigError, match="--alone: expected a probability"):
        combine_corners([index_only, other], tmp_path / "bad.onnx", alone=1.5)
    assert not (tmp_path / "bad.onnx").exists()
    from services.detector.inference import read_metadata
    from services.detector.train import write_metadata

    meta, _ = read_metadata(tmp_path / "ensemble.onnx")
    write_metadata(tmp_path / "ensemble.onnx", {**meta, "corner_alone": "sure"})
    with pytest.raises(ConfigError, match="ensemble.onnx: metadata corner_alone: expected a probability"):
        CornerClassifier(tmp_path / "ensemble.onnx")
    product = combined.probabilities(crops) * CornerClassifier(other).probabilities(crops[0])
    every = ensemble.probabilities(crops)
    assert np.allclose(every, product / product.sum(1, keepdims=True), atol=1e-4)
    # crops the first nets settle are not shown to the others: the first nets' product there
    odd = ensemble.probabilities(crops, settled=lambda p: np.arange(len(p)) % 2 == 0)
    assert np.allclose(odd[::2], combined.probabilities(crops)[::2], atol=1e-4) and np.allclose(odd[1::2], every[1::2], atol=1e-4)
    assert [w.shape for w in corner_nets(tmp_path / "ensemble.onnx")["index"][1].values()] == [
        w.shape for w in CornerNet(12).state_dict().values()]  # each member keeps its own width
    longer = replace(resume_corner_settings(tmp_path / "run" / "last.pt"), epochs=4)
    resumed = train_corners(longer, log=lambda *_: None)
    assert [r["epoch"] for r in resumed["history"]] == [1, 2, 3, 4]
    assert resumed["history"][:3] == first["history"]


def test_a_deck_held_out_of_training_is_read_right_where_the_detector_alone_misreads_it():
    """warwick is held out of every training stage: on these twin photos the real-deck detector
    alone accepts wrong reads, and with the corner check (the shipped ensemble, the default, or
    its single nets) no wrong read is accepted and nearly every photo is read right (most slots by the
    classifier alone, the detector's card being another)."""
    from services.detector.inference import SHIPPED_DECKS_RACK_MODEL, Model
    from tests.test_decks import SHARED_DECKS

    config = CellConfig()
    model = Model(SHIPPED_DECKS_RACK_MODEL)
    alone = RackReader(replace(config, detector=replace(config.detector, corners="off")), model)
    checked = {name: RackReader(replace(config, detector=replace(config.detector, corners=name)), model)
               for name in ("cards-corners", "")}
    deck, wrong_alone, read = resolve_deck(str(SHARED_DECKS / "warwick")), 0, dict.fromkeys(checked, 0)
    for seed in range(49, 59):
        photo, cards = twin_rack_photo(seed, deck=deck)
        truth = [str(c) for c in cards]
        reply = alone.read(photo)[0]
        wrong_alone += reply["ok"] and [c["card"] for c in reply["cards"]] != truth
        for name, reader in checked.items():
            reply = reader.read(photo)[0]
            assert not reply["ok"] or [c["card"] for c in reply["cards"]] == truth, (name, seed)
            assert reply["ok"] or reply["problem"].startswith("slot "), reply["problem"]
            read[name] += reply["ok"]
    # the single nets refuse some: a club the detector takes for a spade; the ensemble (the default) is surer
    assert wrong_alone >= 5 and read["cards-corners"] >= 7 and read[""] >= 9, (wrong_alone, read)


def test_a_slot_the_detector_does_not_confirm_is_looked_at_again_in_wider_crops():
    """nicu (held out of training) prints an index taller than the index crop: its suit is cut off,
    and the detector takes its aces and eights for other cards. With one look the read stops at
    such a slot; the wider second looks read every photo right."""
    from tests.test_decks import SHARED_DECKS

    config = CellConfig()
    one_look = RackReader(replace(config, detector=replace(config.detector, corner_zooms=())))
    zoomed = RackReader(config)
    assert config.detector.corner_zooms and all(z > 1 for z in config.detector.corner_zooms)
    crops = zoomed.views[0]
    quad, wide = crops.quad(np.zeros((480, 640, 3)), 4, (2, -1)), crops.quad(np.zeros((480, 640, 3)), 4, (2, -1), 1.3)
    assert np.allclose(wide.mean(0), quad.mean(0)) and np.allclose(np.ptp(wide, 0), 1.3 * np.ptp(quad, 0))
    deck, read = resolve_deck(str(SHARED_DECKS / "nicu")), {"one look": 0, "zoomed": 0}
    for seed in range(60, 80):
        photo, cards = twin_rack_photo(seed, deck=deck)
        truth = [str(c) for c in cards]
        for name, reader in (("one look", one_look), ("zoomed", zoomed)):
            reply = reader.read(photo)[0]
            assert not reply["ok"] or [c["card"] for c in reply["cards"]] == truth, (name, seed)
            read[name] += reply["ok"]
    assert read["one look"] < read["zoomed"] == 20, read  # session 20's ensemble: 18 with one look (19: 17)


def test_a_zoomed_look_reruns_the_index_nets_alone_and_reads_as_every_net_on_its_crops_would():
    """The face view's crops do not change with the index crop's zoom: its nets' products from the
    first look stand, and the result is the geometric mean of whole reads of each look."""
    from services.detector.corners import combined, zoomed_looks

    reader = RackReader(CellConfig())
    classifier, views = reader.corner_classifier, reader.views
    photo, _ = twin_rack_photo(24)
    slots, offset, zooms = np.array([0, 6, 12]), np.array([1.5, -2.0]), (1.15, 1.3)
    first = classifier.products({v.view.name: v.crops(photo, offset, slots) for v in views})
    assert set(first) == {"index", "face"} and np.allclose(
        combined(first), classifier.probabilities([v.crops(photo, offset, slots) for v in views]), atol=1e-6)
    looks = [classifier.probabilities([v.crops(photo, offset, slots, z if v.view is INDEX_VIEW else 1.0) for v in views])
             for z in (1.0, *zooms)]
    mean = np.exp(np.mean(np.log(np.maximum(looks, 1e-12)), 0))
    assert np.allclose(zoomed_looks(classifier, views, photo, offset, slots, first, zooms),
                       mean / mean.sum(1, keepdims=True), atol=1e-5)
    assert set(classifier.products({"index": views[0].crops(photo, offset, slots)})) == {"index"}


def test_second_looks_are_bounded_zooms_named_at_load(tmp_path):
    from services.core.config import load_config

    path = tmp_path / "cell.toml"
    path.write_text("[detector]\ncorner_zooms = [1.15, 3.0]\n")
    with pytest.raises(ConfigError, match=r"detector\.corner_zooms\[1\]"):
        load_config(path)


def test_training_glare_is_sized_as_on_the_rack_photo_crosses_the_crop_and_comes_to_its_share_of_crops(tmp_path):
    from services.core import optics
    from services.detector.cornertrain import CornerSettings, augment, photo_frame, train_corners

    dark = np.full((72, 48, 3), 40, np.uint8)  # an index crop: the photo's own scale
    assert photo_frame(INDEX_VIEW) == (1280, 960) and photo_frame(VIEWS["face"])[0] < 1280
    on_photo = [optics.glare(np.random.default_rng(s), dark, photo_frame(INDEX_VIEW)) for s in range(40)]
    on_crop = [optics.glare(np.random.default_rng(s), dark) for s in range(40)]
    washed = [float((g > 120).mean()) for g in on_photo]
    # a lamp's highlight is tens of photo pixels across: it always crosses the crop, often most of it;
    # sized to the crop itself it is a speck
    assert min(float(np.abs(g.astype(int) - dark).mean()) for g in on_photo) > 0
    assert np.median(washed) > 0.3 and max(float((g > 120).mean()) for g in on_crop) < 0.1
    crops = np.repeat(dark[None], 200, 0)
    share = [float((augment(crops, np.random.default_rng(2), glare=g, frame=photo_frame(INDEX_VIEW)).numpy().mean((1, 2, 3))
                    > 0.35).mean()) for g in (0.0, 0.3)]
    assert share[0] == 0 and 0.1 < share[1] < 0.4
    with pytest.raises(ConfigError, match="--glare 1.5"):
        train_corners(CornerSettings(train=[], val=[], out=str(tmp_path / "run"), glare=1.5), log=lambda *_: None)
    assert not (tmp_path / "run").exists()
