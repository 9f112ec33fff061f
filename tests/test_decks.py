"""Decks as card faces: loading deck folders and their errors, the index finder against the
measured boxes, synthetic scenes labelled from a deck's faces, the twin dealing a deck, and the
light and optics of real photos."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from services.core import optics
from services.core.cards import DETECTOR_CLASSES, full_deck, parse_card
from services.core.config import ConfigError, load_config
from services.core.decks import (FACE_PX, SHIPPED_DECKS, DeckError, _below, _lost_top, drawn_deck, find_index_box,
                                 find_index_boxes, find_index_glyphs, load_deck_folder, resolve_deck, shipped_deck_names)
from services.detector.dataset import load_dataset
from services.detector.synthetic import _Canvas, write_yolo_dataset
from tests.conftest import ROOT

SHARED_DECKS = ROOT.parent / "shared" / "decks"
# every deck this checkout can see: the shipped ones always, the collection beside the repository where it is
DECK_FOLDERS = sorted({p.parent for p in SHIPPED_DECKS.glob("*/index.json")}
                      | {p.parent for p in SHARED_DECKS.glob("*/index.json")})


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_shipped_decks_are_public_domain_and_load():
    assert set(shipped_deck_names()) == {"knoll", "sylly"}
    for name in shipped_deck_names():
        deck = resolve_deck(name)
        assert len(deck.faces) == 52
        licence = deck.licence.lower()
        assert "public domain" in licence or "cc0" in licence, (name, deck.licence)
        for card, face in deck.faces.items():
            x1, y1, x2, y2 = face.boxes[0]
            assert 0 <= x1 < x2 <= face.size[0] * 0.4 and 0 <= y1 < y2 <= face.size[1] * 0.4, (name, card)


def test_index_finder_agrees_with_the_measured_boxes():
    """The finder, run on every face and checked against the deck's other faces, against the boxes
    measured by hand and by template."""
    agree, alone, total, deck_means = 0, 0, 0, {}
    for folder in DECK_FOLDERS:
        meta = json.loads((folder / "index.json").read_text())
        w, h = meta["size"]
        deck = load_deck_folder(folder)
        faces = {card: (deck.face(card).image, deck.face(card).alpha) for card in full_deck()}
        found = find_index_boxes(faces)
        scores = []
        for card in full_deck():
            x0, y0, x1, y1 = meta["index_boxes"][str(card)]
            measured = (x0 * w, y0 * h, x1 * w, y1 * h)
            scores.append(0.0 if found[card] is None else iou(found[card], measured))
            each = find_index_box(*faces[card])
            alone += each is not None and iou(each, measured) >= 0.7
        deck_means[folder.name] = float(np.mean(scores))
        agree += sum(s >= 0.7 for s in scores)
        total += len(scores)
    # 0.966 with the peers on the 20 decks and the shipped ones, 0.953 each face alone
    assert agree / total >= 0.96 and agree > alone, (agree, alone, total)
    # every deck, those whose suit sign touches a printed frame (nicu) included
    assert min(deck_means.values()) >= 0.8, deck_means


def test_an_index_merged_with_the_picture_under_it_is_taken_back_to_its_peers():
    """A suit sign touching the art below it (a court's picture on a photographed card) takes the
    art into the box of that face alone; against the deck's other faces its bottom edge is theirs."""
    deck = resolve_deck("knoll")
    faces = {card: (deck.face(card).image.copy(), deck.face(card).alpha) for card in full_deck()}
    card = parse_card("7H")
    x0, y0, x1, y1 = (int(v) for v in deck.face(card).boxes[0])
    cv2.rectangle(faces[card][0], (x0 + 3, y1 - 4), (x1 - 3, y1 + 40), (40, 40, 200), -1)
    merged = find_index_box(*faces[card])
    assert merged[3] > y1 + 30  # the face alone: the art went with the suit sign
    found = find_index_boxes(faces)
    assert abs(found[card][3] - deck.face(card).boxes[0][3]) <= 3, (found[card], deck.face(card).boxes[0])
    assert iou(found[card], deck.face(card).boxes[0]) >= 0.85
    untouched = [c for c in full_deck() if c != card]
    assert np.mean([iou(found[c], deck.face(c).boxes[0]) for c in untouched]) >= \
        np.mean([iou(find_index_box(*faces[c]), deck.face(c).boxes[0]) for c in untouched])


def test_a_left_edge_that_took_the_cards_edge_shade_goes_back_to_its_peers():
    """A shade along an enrolled face's left edge can join its glyph (bellot's KD 4 px too far
    left): an edge left of both its rank's and its suit's medians by more than SNUG_LEFT of the index
    height, too little for the peer check, goes back to them. No other card's box moves."""
    deck = resolve_deck(str(SHARED_DECKS / "spider"))
    faces = {card: (cv2.resize(deck.face(card).image, FACE_PX, interpolation=cv2.INTER_AREA),
                    cv2.resize(deck.face(card).alpha, FACE_PX, interpolation=cv2.INTER_AREA)) for card in full_deck()}
    clean = find_index_boxes(faces)
    card = parse_card("4C")
    shaded = faces[card][0].copy()
    (x1, y1, _, y2), _ = find_index_glyphs(*faces[card])
    cv2.rectangle(shaded, (x1 - 5, (y1 + y2) // 2), (x1 + 3, (y1 + y2) // 2 + 2), (40, 40, 40), -1)
    assert find_index_box(shaded, faces[card][1])[0] <= clean[card][0] - 5  # the glyph took the shade
    found = find_index_boxes({**faces, card: (shaded, faces[card][1])})
    assert abs(found[card][0] - clean[card][0]) <= 1
    assert all(found[c] == clean[c] for c in full_deck() if c != card)


def test_the_pieces_of_a_suit_sign_join_it_on_its_own_rows():
    """bellot's enrolled KC: a piece of the picture touched the club's foot by a row, and a second
    piece beside that one, under the first's rows, took the box's right edge 5 px out."""
    rank, sign = (9, 5, 41, 55), (10, 62, 31, 87)
    touching, beside = (23, 86, 31, 103), (38, 87, 46, 102)
    assert _below(rank, [sign, touching, beside])[2] == sign[2]
    half = (10, 70, 31, 80)  # a sign printed in two pieces side by side joins whole
    assert _below(rank, [sign, (32, 64, 40, 85)]) == (10, 62, 40, 87) and _below(rank, [sign, half]) == sign


def test_a_top_that_lost_its_glyphs_apex_climbs_the_ink_above_it_and_a_rank_printed_lower_keeps_its_own():
    """A photographed red 4's thin apex can break off its glyph and go uncounted (bellot's enrolled
    4D and 4H lost 5 and 2 px of their tops); the rows of ink above such a top take it back up to
    the glyph's own top, never past it. knoll prints its 10H lower than its other 10s, paper above."""
    deck = resolve_deck("knoll")
    four, ten = (deck.face(parse_card(card)) for card in ("4H", "10H"))
    found = find_index_box(four.image, four.alpha)
    lowered = (found[0], found[1] + 5, found[2], found[3])
    for peers_top in (found[1], found[1] - 4):
        assert _lost_top(four.image, four.alpha, lowered, peers_top) == found[1]
    own = find_index_box(ten.image, ten.alpha)
    tens = [find_index_box(deck.face(parse_card(c)).image, deck.face(parse_card(c)).alpha)[1] for c in ("10C", "10D", "10S")]
    assert own[1] - np.median(tens) >= 3 and _lost_top(ten.image, ten.alpha, own, float(np.median(tens))) == own[1]
    faces = {card: (deck.face(card).image, deck.face(card).alpha) for card in full_deck()}
    assert find_index_boxes(faces)[parse_card("10H")][1] == own[1]


def test_boxes_come_from_the_finder_when_index_json_has_none(tmp_path):
    deck = tmp_path / "mine"
    shutil.copytree(SHIPPED_DECKS / "knoll", deck)
    meta = json.loads((deck / "index.json").read_text())
    measured = meta.pop("index_boxes")
    (deck / "index.json").write_text(json.dumps(meta))
    loaded = load_deck_folder(deck)
    w, h = meta["size"]
    for card in ("AS", "10H", "QC", "7D"):
        x0, y0, x1, y1 = measured[card]
        assert iou(loaded.face(parse_card(card)).boxes[0], (x0 * w, y0 * h, x1 * w, y1 * h)) > 0.7


def _broken(tmp_path, change) -> str:
    deck = tmp_path / "broken"
    shutil.copytree(SHIPPED_DECKS / "sylly", deck)
    change(deck)
    with pytest.raises(DeckError) as info:
        load_deck_folder(deck)
    return str(info.value)


def test_bad_deck_folders_are_refused_naming_file_and_problem(tmp_path):
    assert "card 7H is missing" in _broken(tmp_path / "a", lambda d: (d / "7H.png").unlink())
    message = _broken(tmp_path / "b", lambda d: (d / "QS.png").write_bytes(b"not a png"))
    assert "QS.png" in message and "not a readable image" in message
    message = _broken(tmp_path / "c", lambda d: cv2.imwrite(str(d / "AS.png"), np.zeros((100, 300, 3), np.uint8)))
    assert "AS.png" in message and "not card-shaped" in message
    message = _broken(tmp_path / "d", lambda d: cv2.imwrite(str(d / "KD.png"), np.zeros((100, 70, 3), np.uint8)))
    assert "KD.png" in message and "the deck's other faces are 103 x 138" in message
    message = _broken(tmp_path / "e", lambda d: (d / "index.json").write_text("{oops"))
    assert "index.json" in message and "not valid JSON" in message

    def bad_box(d):
        meta = json.loads((d / "index.json").read_text())
        meta["index_boxes"]["2C"] = [0.5, 0.1, 0.2, 0.3]
        (d / "index.json").write_text(json.dumps(meta))

    assert "index_boxes['2C']" in _broken(tmp_path / "f", bad_box)
    with pytest.raises(DeckError, match="no such deck folder"):
        load_deck_folder(tmp_path / "nowhere")


def test_sim_deck_in_the_config_is_checked_at_load(tmp_path):
    config = tmp_path / "cell.toml"
    config.write_text('[sim]\ndeck = "no-such-deck"\n')
    with pytest.raises(ConfigError, match=r"sim\.deck: 'no-such-deck' is neither a deck folder"):
        load_config(config)
    config.write_text(f'[sim]\ndeck = "{SHIPPED_DECKS / "sylly"}"\n')
    assert load_config(config).sim.deck.endswith("sylly")


def test_a_pasted_face_is_labelled_at_its_index():
    """A card warped into a scene: its label is the warped index box, with the card's class, and
    the ink inside the box is the face's index."""
    deck = resolve_deck("knoll")
    card = parse_card("9D")
    face = deck.face(card)
    canvas = _Canvas(np.full((480, 640, 3), (40, 120, 40), np.uint8))
    H = cv2.getRotationMatrix2D((0, 0), 10, 0.5)  # turned 10 degrees, half size
    H = np.vstack([H + [[0, 0, 250], [0, 0, 100]], [0, 0, 1]])
    canvas.paste_card(face, card, H)
    boxes, classes, _, _ = canvas.visible_labels()
    assert [DETECTOR_CLASSES[c] for c in classes] == ["9D", "9D"]  # top-left and bottom-right
    quad = cv2.perspectiveTransform(np.float32([[[x, y] for x in face.boxes[0][::2] for y in face.boxes[0][1::2]]]), H)[0]
    assert np.allclose(boxes[0], [*quad.min(0), *quad.max(0)], atol=0.5)
    x1, y1, x2, y2 = boxes[0].astype(int)
    red = canvas.image[y1:y2, x1:x2, 2].astype(int) - canvas.image[y1:y2, x1:x2, 1]
    assert (red > 100).mean() > 0.1  # the red 9 and diamond, not felt or paper


def test_an_index_hidden_in_part_is_kept_apart_from_the_labels():
    """An index a neighbour covers in part, or the frame cuts, is not labelled but given as partly
    hidden (clipped to the image); one covered whole is neither."""
    deck = resolve_deck("knoll")
    card = parse_card("9D")
    face = deck.face(card)
    canvas = _Canvas(np.full((480, 640, 3), (40, 120, 40), np.uint8))
    left = -(face.boxes[0][0] + face.boxes[0][2]) / 4  # at half size, the top-left index half past the frame
    canvas.paste_card(face, card, np.array([[0.5, 0, left], [0, 0.5, 100], [0, 0, 1]]))
    boxes, classes, hidden, hidden_classes = canvas.visible_labels()
    assert [DETECTOR_CLASSES[c] for c in classes] == ["9D"] and [DETECTOR_CLASSES[c] for c in hidden_classes] == ["9D"]
    assert hidden[0][0] == 0 and hidden[0][2] > 0  # the top-left index, cut by the frame, clipped to it
    bx1, by1, bx2, by2 = boxes[0]  # the bottom-right index, then half covered by a neighbour
    canvas.occlude(np.array([[bx1 - 2, by1 - 2], [(bx1 + bx2) / 2, by1 - 2], [(bx1 + bx2) / 2, by2 + 2], [bx1 - 2, by2 + 2]]), (0, 0, 0))
    boxes, classes, hidden, hidden_classes = canvas.visible_labels()
    assert len(boxes) == 0 and len(hidden) == 2
    canvas.occlude(np.array([[bx1 - 2, by1 - 2], [bx2 + 2, by1 - 2], [bx2 + 2, by2 + 2], [bx1 - 2, by2 + 2]]), (0, 0, 0))
    assert len(canvas.visible_labels()[2]) == 1  # covered whole: not even partly hidden


def test_synth_with_decks_writes_labels_decks_and_samples(tmp_path):
    decks = (resolve_deck("sylly"), drawn_deck("classic"))
    write_yolo_dataset(tmp_path, 6, seed=3, decks=decks, progress=False)
    items = load_dataset(tmp_path)
    assert len(items) == 6 and sum(len(it.boxes) for it in items) > 6
    assert sum(len(it.hidden_boxes) for it in items) > 0  # the partly hidden indices, read back
    lines = (tmp_path / "decks.txt").read_text().split()
    assert lines[1::2] == ["sylly", "classic"] * 3
    sheet = cv2.imread(str(tmp_path / "samples.jpg"))
    assert sheet is not None and sheet.shape[1] >= 4 * 320


def test_synth_command_takes_deck_folders(tmp_path):
    from services.detector.cli import main

    assert main(["synth", "--decks", str(SHIPPED_DECKS / "knoll"), "--out", str(tmp_path / "s"), "--count", "2"]) == 0
    assert (tmp_path / "s" / "decks.txt").read_text().split()[1::2] == ["knoll", "knoll"]
    assert main(["synth", "--decks", str(tmp_path / "missing"), "--out", str(tmp_path / "t"), "--count", "1"]) == 2
    assert not (tmp_path / "t").exists()


def test_the_twin_deals_the_configured_deck():
    from services.core.config import CellConfig, SimConfig
    from sim.photos import nudged_camera
    from sim.twin import Twin

    twin = Twin(CellConfig(sim=SimConfig(deck="sylly")))
    camera = nudged_camera(twin.geometry, [0] * 6)
    try:
        cards = twin.deal(seed=3)
        twin.fill_rack(cards)
        sylly = twin.render(camera)
        twin.deal(cards, deck=drawn_deck("classic"))
        twin.fill_rack(cards)
        classic = twin.render(camera)
    finally:
        twin.close()
    # the same cards in the same slots look different in another deck: sylly's thick black frames
    assert np.abs(sylly.astype(int) - classic).mean() > 3


def test_a_highlight_laid_at_a_point_washes_it_towards_white_where_the_glare_is_laid():
    image = np.full((480, 640, 3), 90, np.uint8)
    for seed in range(10):
        lit = optics.glare_over(np.random.default_rng(seed), image, (300, 200))
        assert lit[200, 300].min() >= 0.3 * 90 + 0.7 * 255 - 1 and (lit[0, 0] == 90).all()
        plain = optics.realistic(np.random.default_rng(seed), image)
        over = optics.realistic(np.random.default_rng(seed), image, highlights_at=[(300, 200)])
        patch = np.s_[195:205, 295:305]
        assert over[patch].mean() > plain[patch].mean() + 50


def test_optics_are_seeded_and_change_the_photo():
    image = np.full((120, 160, 3), 180, np.uint8)
    cv2.putText(image, "AS", (20, 80), cv2.FONT_HERSHEY_SIMPLEX, 2, (20, 20, 20), 4)
    for kind in optics.KINDS:
        step = getattr(optics, kind)
        a = step(np.random.default_rng(1), image.copy())
        b = step(np.random.default_rng(1), image.copy())
        assert a.shape == image.shape and a.dtype == np.uint8
        assert np.array_equal(a, b), kind
        assert np.abs(a.astype(int) - image).mean() > 0.2, kind
