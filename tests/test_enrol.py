"""Enrolling a deck from photos: single-card photos and a sheet of cards rendered by the twin
(random light and pose), the faces' corners and index boxes against the truth, and the errors
(a missing card, a card found twice, an unreadable photo) that leave nothing written."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.core.cards import full_deck, parse_cards
from services.core.config import CellConfig
from services.core.decks import DeckError, load_deck_folder, resolve_deck
from services.core.decks import FACE_PX, even_light, face_mask, find_index_box
from services.detector.enrol import (corner_error, enrol_photos, extract_faces, face_corner_errors, index_box_errors,
                                     orient_deck, rectify)
from sim.photos import table_photo, write_card_photos
from sim.twin import Twin


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """52 phone-like twin photos of the shipped knoll deck, and each card's true corners."""
    folder = tmp_path_factory.mktemp("photos")
    return folder, write_card_photos(folder, resolve_deck("knoll"), seed=21, progress=False)


def test_every_face_is_found_within_2_px_of_its_true_corners(photos):
    folder, truth = photos
    errors = face_corner_errors(folder, truth)
    assert len(errors) == 52 and max(errors.values()) <= 2.0, sorted(errors.items(), key=lambda e: -e[1])[:5]
    # each side on the peak of its edge's step, not on its outer tail (1.38 px when it was: 0.47 now)
    assert np.median(list(errors.values())) <= 0.8, np.median(list(errors.values()))


def test_a_thick_dark_border_on_a_dark_table_is_the_cards_edge(tmp_path):
    """sylly's thick black frame on the dark felt: the outline finds the frame's inner edge, a
    step too weak in plain colour for the card's edge beyond it (up to 8 px off before: 0.3-1.9 now)."""
    truth = write_card_photos(tmp_path, resolve_deck("sylly"), seed=6007, progress=False)
    errors = face_corner_errors(tmp_path, truth)
    assert max(errors.values()) <= 2.0, sorted(errors.items(), key=lambda e: -e[1])[:5]


def test_a_thin_black_outline_on_a_dark_table_is_inside_the_cards_edge(tmp_path):
    """xpat2's faces are drawn with a one-pixel black outline (0.8 mm): on a dimly lit felt it is
    nearly the table's colour, and sides had stopped at its inner step, all four 1.2-1.6 px inside
    (up to 2.24 px off before: 1.54 now)."""
    from tests.test_decks import SHARED_DECKS

    truth = write_card_photos(tmp_path, resolve_deck(str(SHARED_DECKS / "xpat2-nox-large")), seed=5009, progress=False)
    errors = face_corner_errors(tmp_path, truth)
    assert max(errors.values()) <= 2.0, sorted(errors.items(), key=lambda e: -e[1])[:5]


def test_a_deck_with_a_bold_index_under_uneven_light_is_enrolled(tmp_path):
    """nicu in these photos (seed 2027) was refused twice: its 6H is small and turned, its
    outline's polygon 7.6 px off a short side, more than the side fit looked for its points; then
    KC's paper colour came out black (its bold K and club outnumbered any one shade of the paper)."""
    from tests.test_decks import SHARED_DECKS

    truth = write_card_photos(tmp_path / "photos", resolve_deck(str(SHARED_DECKS / "nicu")), seed=2027, progress=False)
    faces = extract_faces(tmp_path / "photos", progress=False)
    assert len(faces) == 52 and corner_error(faces["6H"][2], truth["6H"]) <= 2.0
    deck = load_deck_folder(enrol_photos(tmp_path / "photos", tmp_path / "deck", progress=False))
    assert len(deck.faces) == 52
    # its suit signs touch a printed frame, and the table shows beyond its rounded corners: the
    # finder took the frame with the suit, or the table's corner for the rank (127 px median, 3.9 now)
    errors = index_box_errors(tmp_path / "deck", SHARED_DECKS / "nicu")
    assert errors["KC"] <= 5.0 and np.median(list(errors.values())) <= 5.0, sorted(errors.items(), key=lambda e: -e[1])[:8]


def test_a_soft_shadow_across_a_face_is_taken_off_with_the_light():
    """A phone photo's shadow (a hand) darkened the lower two thirds of spider's enrolled 5D by half:
    the paper plane left it in the face, whose corner's paper colour came out the shadow's grey, and
    the index finder boxed the white paper above it as ink (8 px off). Each face of knoll here lies
    under a light falling across it and the half of them under such a shadow."""
    deck = resolve_deck("knoll")
    y, x = np.mgrid[:FACE_PX[1], :FACE_PX[0]].astype(np.float32)
    ramp = 0.75 + 0.25 * x / FACE_PX[0]
    edge = cv2.GaussianBlur((y > 0.3 * FACE_PX[1]).astype(np.float32), (0, 0), 8)
    clean, lit = {}, {}
    for k, card in enumerate(full_deck()[:12]):
        face = cv2.resize(deck.face(card).image, FACE_PX, interpolation=cv2.INTER_AREA)
        shade = ramp * (1 - 0.5 * edge) if k % 2 else ramp
        clean[str(card)], lit[str(card)] = face, (face * shade[..., None]).astype(np.uint8)
    evened = even_light(lit)
    mask = cv2.erode(face_mask(), np.ones((15, 15), np.uint8)) > 0
    alpha = face_mask()
    for name, face in clean.items():
        paper = mask & (face.min(2) > 230)
        off = np.abs(evened[name].astype(np.int32) - face)[paper].max(1)
        assert np.percentile(off, 99) <= 25, (name, np.percentile(off, 99))
        found, true = find_index_box(evened[name], alpha), find_index_box(face, alpha)
        assert np.abs(np.subtract(found, true)).max() <= 1, (name, found, true)


def test_enrolled_deck_folder_loads_and_its_index_boxes_match_the_measured_ones(photos, tmp_path):
    folder, _ = photos
    out = enrol_photos(folder, tmp_path / "my-deck", progress=False)
    deck = load_deck_folder(out)
    assert len(deck.faces) == 52 and deck.face(full_deck()[0]).size == FACE_PX
    meta = json.loads((out / "index.json").read_text())
    assert meta["enrolled_from"]["AS"]["photo"] == "AS.jpg"
    errors = list(index_box_errors(out, Path(resolve_deck("knoll").source)).values())
    assert np.median(errors) <= 3.0 and np.mean(np.array(errors) <= 8.0) >= 0.85, sorted(errors)[-8:]  # 2.2 measured
    sheet = cv2.imread(str(out / "contact-sheet.png"))
    assert sheet is not None and sheet.shape[1] >= 13 * FACE_PX[0] // 2


def _turned_half(deck, seed: int) -> tuple[dict, set]:
    """Each face of ``deck`` at the enrolment's size, about half of them turned round: the faces as
    :func:`extract_faces` gives them, and the names of those turned."""
    rng = np.random.default_rng(seed)
    faces, turned = {}, set()
    for card in full_deck():
        face = cv2.resize(deck.face(card).image, FACE_PX, interpolation=cv2.INTER_AREA)
        if rng.random() < 0.5:
            face = cv2.rotate(face, cv2.ROTATE_180)
            turned.add(str(card))
        faces[str(card)] = (face, f"{card}.jpg", np.zeros((4, 2)))
    return faces, turned


def test_faces_are_turned_the_way_they_were_printed_up():
    """bellot prints each card off its centre, so its lower index turned round sits 2 px from its
    upper one: every face turned round is turned back. On a deck printed on its centre (spider) only
    the faces with a centre pip can tell, and the others are left as they came."""
    from tests.test_decks import SHARED_DECKS

    faces, turned = _turned_half(resolve_deck(str(SHARED_DECKS / "bellot")), seed=1)
    oriented = orient_deck(faces)
    assert {n for n in faces if oriented[n][0] is not faces[n][0]} == turned
    assert all(np.array_equal(oriented[n][2], np.roll(faces[n][2], 2, 0)) for n in turned)

    faces, turned = _turned_half(resolve_deck(str(SHARED_DECKS / "spider")), seed=2)
    oriented = orient_deck(faces)
    pips = {n for n in faces if n[:-1] in ("A", "3", "5", "9") and n[-1] != "D"}
    assert {n for n in faces if oriented[n][0] is not faces[n][0]} == turned & pips


def test_a_deck_printed_off_its_centre_is_enrolled_with_its_index_boxes_where_it_prints_them(tmp_path):
    """bellot from 52 twin photos (seed 2027): a face photographed upside down had its lower index
    taken for its upper one, 2 px off, and 52 % of the index boxes lay within 2 px of index.json's
    (96 % with each face turned the way it is printed up)."""
    from tests.test_decks import SHARED_DECKS

    write_card_photos(tmp_path / "photos", resolve_deck(str(SHARED_DECKS / "bellot")), seed=2027, progress=False)
    errors = np.array(list(index_box_errors(enrol_photos(tmp_path / "photos", tmp_path / "deck", progress=False),
                                            SHARED_DECKS / "bellot").values()))
    assert np.mean(errors <= 2.0) >= 0.9, np.sort(errors)[-10:]


def test_a_face_is_cut_where_the_card_is_to_a_fraction_of_a_pixel(tmp_path):
    """Rectified at its true corners, a twin photo's face lies on the deck's own face: the card's
    corners are the outer corners of the face's corner pixels (half a pixel down and right before)."""
    deck = resolve_deck("knoll")
    twin = Twin(CellConfig())
    try:
        rng = np.random.default_rng(3)
        shifts = []
        for card in full_deck()[:6]:
            photo, corners = table_photo(twin, rng, deck, [card], light=False)
            cut = cv2.cvtColor(rectify(photo, corners[0]), cv2.COLOR_BGR2GRAY).astype(np.float32)
            own = cv2.resize(cv2.cvtColor(deck.face(card).image, cv2.COLOR_BGR2GRAY), FACE_PX,
                             interpolation=cv2.INTER_AREA).astype(np.float32)
            window = cv2.createHanningWindow((FACE_PX[0] - 20, FACE_PX[1] - 20), cv2.CV_32F)
            shifts.append(cv2.phaseCorrelate(own[10:-10, 10:-10], cut[10:-10, 10:-10], window)[0])
    finally:
        twin.close()
    assert np.abs(shifts).max() <= 0.3, np.round(shifts, 2)


def test_enrolled_faces_carry_the_cards_print_not_each_photos_light(photos, tmp_path):
    """Each photo has its own light (brightness 0.6-1.3 with a fall-off across it, warm to cold,
    a black level): the enrolled faces share one paper colour at full brightness (photographed:
    124 levels apart, enrolled: 2)."""
    folder, _ = photos
    deck = load_deck_folder(enrol_photos(folder, tmp_path / "deck", progress=False))

    def paper(image):  # beside the pips, inside the edge: its brightest fifth, per channel
        band = image[60:-60, 12:24].reshape(-1, 3)
        return np.median(band[band.min(1) >= np.percentile(band.min(1), 80)], 0)

    photographed = np.array([paper(rectify(cv2.imread(str(folder / f"{c}.jpg")), q)) for c, (_, _, q) in
                             extract_faces(folder, progress=False).items()])
    enrolled = np.array([paper(deck.face(c).image) for c in full_deck()])
    assert np.ptp(photographed, 0).max() >= 60, np.ptp(photographed, 0)  # the photos' light does differ
    assert np.ptp(enrolled, 0).max() <= 6 and enrolled.min() >= 245, (np.ptp(enrolled, 0), enrolled.min(0))


def test_a_sheet_of_cards_is_read_in_reading_order(tmp_path):
    cards = parse_cards("AS KH 10D 7C 2S 9H".split())
    twin = Twin(CellConfig())
    try:
        photo, truth = table_photo(twin, np.random.default_rng(4), resolve_deck("knoll"), cards, columns=3)
    finally:
        twin.close()
    cv2.imwrite(str(tmp_path / "sheet.jpg"), photo)
    (tmp_path / "sheet.txt").write_text("as kh td\n7c 2s 9h\n")  # any case, T for ten
    from services.detector.enrol import find_cards

    quads = find_cards(photo, 6)
    errors = [corner_error(q, t) for q, t in zip(quads, truth)]
    assert max(errors) <= 2.5, errors  # smaller cards than the single-card photos: ~1.6-2.0 px measured
    with pytest.raises(DeckError, match="no photo of .*(2C|3C)"):  # the other 46 are missing
        extract_faces(tmp_path, progress=False)


def _enrol_fails(photos_dir, out, match):
    with pytest.raises(DeckError, match=match):
        enrol_photos(photos_dir, out, progress=False)
    assert not out.exists()


def test_enrolment_errors_name_the_card_or_photo_and_write_nothing(photos, tmp_path):
    folder, _ = photos
    broken = tmp_path / "photos"
    shutil.copytree(folder, broken)
    (broken / "QD.jpg").unlink()
    _enrol_fails(broken, tmp_path / "a", "no photo of QD")
    shutil.copy(broken / "AS.jpg", broken / "qd.png")
    shutil.copy(broken / "AS.jpg", broken / "as.png")
    _enrol_fails(broken, tmp_path / "b", "card AS was already found in")
    (broken / "as.png").unlink()
    (broken / "qd.png").write_bytes(b"not an image")
    _enrol_fails(broken, tmp_path / "c", "qd.png: not a readable image")
    (broken / "qd.png").unlink()
    cv2.imwrite(str(broken / "QD.jpg"), np.full((480, 640, 3), (40, 90, 50), np.uint8))  # an empty table
    _enrol_fails(broken, tmp_path / "d", "QD.jpg: found 0 card outline")
    shutil.copy(folder / "QD.jpg", broken / "QD.jpg")
    cv2.imwrite(str(broken / "QX.jpg"), np.zeros((10, 10, 3), np.uint8))
    _enrol_fails(broken, tmp_path / "e", "QX.jpg: card 'QX' has an invalid suit")


def test_a_time_limited_fine_tune_on_an_enrolled_deck(tmp_path, capsys):
    import re
    import time

    import torch

    from services.detector.boxes import SHIPPED_BOXES, BoxClassifier
    from services.detector.corners import BOX_VIEW, CornerClassifier
    from services.detector.cornertrain import corner_nets
    from services.detector.finetune import DeckData, finetune_on_deck, report_lines
    from services.detector.inference import SHIPPED_MODEL, Model

    started = time.time()
    report = finetune_on_deck(str(SHIPPED_MODEL), str(resolve_deck("sylly").source), 0.75, str(tmp_path / "ft"),
                              data=DeckData(scenes=6, twin_photos=2, replay=6, held_out=3, face_crops=64,
                                                                 replay_crops=64, held_out_photos=1, box_scenes=4),
                              reserve_s=15, known_accuracy=None, box_known_accuracy=None,  # every one fine-tuned
                              detector_blend=0.0, box_blend=0.0, log=lambda *_: None)
    assert time.time() - started < 0.75 * 60 + 30  # stopped on its budget (a generous margin for a busy machine)
    assert report["steps"] >= 1 and set(report["before"]) == set(report["after"]) == {"sylly", "known decks"}
    assert report["after"] == report["before"]  # blend 0: the detector's weights taken all the way back to the base's
    tuned_boxes, base_boxes = (corner_nets(path)[BOX_VIEW.name][0]
                               for path in (tmp_path / "ft/boxes/box-0/cards-corners.onnx", SHIPPED_BOXES))
    assert all(torch.equal(tuned_boxes[k], w) for k, w in base_boxes.items() if w.is_floating_point())  # ... and the box classifier's
    assert Model(report["onnx"]).input_hw == (480, 640) and Model(report["rack_onnx"]).input_hw == (192, 640)
    assert set(report["corners_before"]) == set(report["corners_after"]) == {"sylly", "known decks"}
    CornerClassifier(report["corners_onnx"])  # loads as a corner classifier
    BoxClassifier(report["boxes_onnx"])  # ... and the second stage as a box classifier
    assert Path(report["corners_onnx"]).is_relative_to(tmp_path)
    # the fine-tuned box classifier is kept only where the second stage reads the held-out scenes better with it
    choice = report["boxes_choice"]
    base_better = sum(choice["base"].values()) >= sum(choice["fine-tuned"].values())
    assert report["two_stage_after"] == choice["base" if base_better else "fine-tuned"]
    assert report["kept"] == []
    assert any(line.startswith("  the base box classifier kept") for line in report_lines(report)) == base_better
    assert Path(report["boxes_onnx"]) == (SHIPPED_BOXES if base_better else tmp_path / "ft/boxes/box-0/cards-corners.onnx")
    assert "sylly" not in report["replayed"] and {"knoll", "classic"} <= set(report["replayed"])  # not its own deck
    assert set(report["two_stage_before"]) == set(report["two_stage_after"]) == {"sylly", "known decks"}
    etas = [int(m) * 60 + int(s) for m, s in re.findall(r"eta (\d+)m(\d+)s", capsys.readouterr().err)]
    assert etas and max(etas) <= 45, max(etas)  # the progress counts down to the budget's end, not a million steps'


def test_a_fine_tune_replays_the_decks_it_is_given_once_each_and_refuses_a_bad_one_a_name_met_twice_or_too_short_a_budget(tmp_path):
    from services.core.decks import SHIPPED_DECKS
    from services.core.errors import ConfigError
    from services.detector.finetune import finetune_on_deck, known_decks
    from services.detector.inference import SHIPPED_MODEL

    own = shutil.copytree(SHIPPED_DECKS / "knoll", tmp_path / "table-deck")
    names = [d.name for d in known_decks(("knoll", str(SHIPPED_DECKS / "knoll"), str(own), "classic"))]
    assert sorted(names) == sorted(set(names)) and {"knoll", "table-deck", "sylly", "classic"} <= set(names)
    twin = shutil.copytree(own, tmp_path / "other" / "knoll")
    with pytest.raises(DeckError, match=f"two decks named 'knoll' to replay: .*shipped_decks/knoll and {twin}"):
        known_decks((str(twin),))
    with pytest.raises(DeckError, match="'nowhere' is neither a deck folder"):
        finetune_on_deck(str(SHIPPED_MODEL), str(own), 5, str(tmp_path / "ft"), replay=("nowhere",))
    with pytest.raises(ConfigError, match="box classifier blend 1.5: the share of the fine-tune's change to keep is between 0 and 1"):
        finetune_on_deck(str(SHIPPED_MODEL), str(own), 20, str(tmp_path / "ft"), box_blend=1.5)
    with pytest.raises(ConfigError, match="--minutes 4: too short a budget .data, export and figures take 5.7 minutes"):
        finetune_on_deck(str(SHIPPED_MODEL), str(own), 4, str(tmp_path / "ft"))
    assert not (tmp_path / "ft").exists()  # nothing written


@pytest.fixture
def detector(sessions, tmp_path):
    from dataclasses import replace

    from services.core.zservice import Client
    from services.detector.service import DetectorService

    config = CellConfig()
    config = replace(config, detector=replace(config.detector, annotated_dir=str(tmp_path / "det")))
    service = DetectorService(sessions(), config)
    yield service, Client(sessions(), config.prefix)
    service.close()


def _rack_jpeg(deck: str = "knoll") -> tuple[bytes, list[str]]:
    from tests.conftest import twin_rack_photo

    photo, cards = twin_rack_photo(11, deck=resolve_deck(deck))
    return cv2.imencode(".jpg", photo)[1].tobytes(), [str(c) for c in cards]


def _swapped_only_when_good(client, key: str, shipped, refused: list, tmp_path) -> None:
    """Each of ``refused`` ((request, error code)) leaves the detector's ``key`` model in use and
    reading as before; then a good copy of ``shipped`` is checked on the last photo and swapped in."""
    from services.core.errors import RemoteError
    from services.core.zservice import Binary

    jpeg, cards = _rack_jpeg()
    assert client.call("detector", "detect", Binary(jpeg), timeout=30)["ok"]
    for request, code in refused:
        with pytest.raises(RemoteError) as err:
            client.call("detector", "load", request, timeout=30)
        assert err.value.code == code and all(Path(v).name in err.value.message for v in request.values())
        assert client.state("detector")[key] == str(shipped)  # the old one is still in use
        assert [c["card"] for c in client.call("detector", "detect", Binary(jpeg), timeout=30)["cards"]] == cards
    copy = tmp_path / f"copy-{key}.onnx"
    copy.write_bytes(Path(shipped).read_bytes())
    reply = client.call("detector", "load", {key: str(copy)}, timeout=30)
    assert reply["checked"] == 1 and reply["cards"] == cards and client.state("detector")[key] == str(copy)


def test_a_model_is_swapped_only_after_it_reads_the_check_photo(detector, tmp_path):
    from services.detector.inference import SHIPPED_DECKS_RACK_MODEL
    from services.detector.model import CornerNet
    from services.detector.train import export_onnx

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(SHIPPED_DECKS_RACK_MODEL.read_bytes()[:4000])
    untrained = export_onnx(CornerNet(), tmp_path / "untrained.onnx", (192, 640))
    _swapped_only_when_good(detector[1], "model", SHIPPED_DECKS_RACK_MODEL,
                            [({"model": str(broken)}, "bad_config"), ({"model": str(untrained)}, "detection_failed")],
                            tmp_path)


def test_a_corner_classifier_is_swapped_only_when_it_is_one(detector, tmp_path):
    from services.detector.corners import SHIPPED_ENSEMBLE
    from services.detector.inference import SHIPPED_DECKS_RACK_MODEL

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(SHIPPED_ENSEMBLE.read_bytes()[:3000])
    _swapped_only_when_good(detector[1], "corners", SHIPPED_ENSEMBLE,
                            [({"corners": str(broken)}, "bad_config"), ({"corners": str(SHIPPED_DECKS_RACK_MODEL)}, "bad_config"),
                             ({}, "bad_request")], tmp_path)
    assert detector[1].state("detector")["model"] == str(SHIPPED_DECKS_RACK_MODEL)  # the detector stays


def test_a_box_classifier_is_swapped_only_when_it_is_one(detector, tmp_path):
    from services.detector.boxes import SHIPPED_BOXES
    from services.detector.corners import SHIPPED_ENSEMBLE

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(SHIPPED_BOXES.read_bytes()[:3000])
    _swapped_only_when_good(detector[1], "boxes", SHIPPED_BOXES,
                            [({"boxes": str(broken)}, "bad_config"), ({"boxes": str(SHIPPED_ENSEMBLE)}, "bad_config")],
                            tmp_path)
    assert detector[1].state("detector")["corners"] == str(SHIPPED_ENSEMBLE)  # the corner classifier stays


def test_the_cells_deck_is_loaded_only_when_it_is_a_deck_folder_and_then_reads_the_slots(detector, tmp_path):
    from services.core.errors import RemoteError
    from services.core.zservice import Binary

    client = detector[1]
    jpeg, cards = _rack_jpeg()
    assert client.call("detector", "detect", Binary(jpeg), timeout=30)["ok"] and client.state("detector")["deck"] == "unknown"
    bad = tmp_path / "half-a-deck"
    bad.mkdir()
    (bad / "AS.png").write_bytes(b"not an image")
    with pytest.raises(RemoteError) as err:
        client.call("detector", "load", {"deck": str(bad)}, timeout=30)
    assert err.value.code == "bad_config" and str(bad) in err.value.message
    assert client.state("detector")["deck"] == "unknown"  # nothing changed
    knoll = resolve_deck("knoll").source
    reply = client.call("detector", "load", {"deck": knoll}, timeout=30)
    assert reply["deck"] == knoll == client.state("detector")["deck"] and reply["cards"] == cards
    assert [c["card"] for c in client.call("detector", "detect", Binary(jpeg), timeout=30)["cards"]] == cards


def test_the_cell_enrols_its_own_deck_fine_tunes_on_it_and_loads_the_new_models(tmp_path):
    from contextlib import ExitStack
    from dataclasses import replace

    from services.conductor.enrol import SETS, rack_photo_path
    from services.conductor.robot import enrol_deck, start_cell
    from services.core.config import SimConfig
    from services.detector.finetune import DETECTOR_BLEND, FROZEN, DeckData
    from services.detector.inference import Model
    from tests.conftest import free_port

    config = replace(CellConfig(), sim=SimConfig(deck="sylly"))
    config = replace(config, detector=replace(config.detector, annotated_dir=str(tmp_path / "det")))
    said = []
    small = DeckData(scenes=6, twin_photos=2, replay=6, held_out=3, face_crops=64, replay_crops=64, held_out_photos=1,
                     box_scenes=4)
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack,
                            ("arm", "camera", "detector", "strategy", "conductor"))
        report = enrol_deck(client, config, tmp_path / "cell-deck", 0.75, log=said.append, data=small, reserve_s=15)
        world = client.state("sim")["cards"]
        detector = client.state("detector")
    assert said[0].startswith("set 1 of 4:") and " ".join(map(str, SETS[0])) in said[0]
    assert all(state["where"] == "play" for state in world.values())  # the last set was played out of the rack
    assert detector["model"] == report["rack_onnx"] and detector["corners"] == report["corners_onnx"]
    assert detector["boxes"] == report["boxes_onnx"] and Path(detector["deck"]) == tmp_path / "cell-deck"
    meta = Model(report["rack_onnx"]).meta  # its first layers the base's, the rest all its own
    assert (meta["frozen"], meta["blend"]) == (",".join(FROZEN), str(DETECTOR_BLEND)) == ("stem,p3", "1.0")
    assert report["loaded"]["checked"] == 4 and rack_photo_path(tmp_path / "cell-deck", 3).exists()
    deck, truth = load_deck_folder(tmp_path / "cell-deck"), resolve_deck("sylly")
    for card in full_deck():
        mine = cv2.cvtColor(deck.face(card).image, cv2.COLOR_BGR2GRAY)[:FACE_PX[1] // 3]
        true = cv2.cvtColor(cv2.resize(truth.face(card).image, FACE_PX), cv2.COLOR_BGR2GRAY)[:FACE_PX[1] // 3]
        assert np.corrcoef(mine.ravel(), true.ravel())[0, 1] > 0.6, card  # the card's own upper face
