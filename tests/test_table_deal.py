"""Cards dealt anywhere (issue 19): the camera model and its ChArUco calibration, the scattered
deal in the twin, the card backs found in the overview photo, and table-deal rounds with their holds."""
from __future__ import annotations

import numpy as np
import pytest

from services.core.camera_model import CameraModel
from services.core.config import CellConfig, load_config
from services.core.errors import BadRequest, ConfigError
from services.core.poses import pose_to_matrix


def test_the_camera_model_maps_pixels_to_the_plane_they_came_from():
    config = CellConfig()
    model = CameraModel.nominal(config)
    model = CameraModel(model.K, np.array([0.05, -0.02, 0.001, -0.001, 0.0]), model.hand_eye, model.size, "test")
    tcp = pose_to_matrix(config.cell.overview_pose)
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(350, 650, 20), rng.uniform(-450, -250, 20), np.full(20, 1.5)]
    pixels = model.project(points, tcp)
    assert np.allclose(model.to_plane(pixels, tcp, (0, 0, 1.5)), points, atol=1e-6)
    H = model.table_homography(tcp, 1.5, (300.0, -500.0), 0.5)  # undistorted photo -> top-down picture
    undistorted = model.K @ np.c_[np.linalg.inv(model.camera_frame(tcp))[:3] @ np.c_[points, np.ones(20)].T].T.T
    undistorted = (undistorted[:2] / undistorted[2]).T
    mapped = (H @ np.c_[undistorted, np.ones(20)].T).T
    assert np.allclose(mapped[:, :2] / mapped[:, 2:] * 0.5 + (300.0, -500.0), points[:, :2], atol=1e-6)


def test_the_charuco_calibration_on_the_twin_meets_its_residual_targets(tmp_path, capsys):
    """Photos of the board at many arm poses; the model's residual on marks at the deal area and
    the rack (both depths) is within 1.5 mm RMS, where the paper's affine map is not."""
    from services.arm.cli import main

    path = tmp_path / "cell.toml"
    path.write_text('table = "t1"\n')
    assert main(["calibrate", "--board", "--config", str(path)]) == 0
    printed = capsys.readouterr().out
    assert "ChArUco board" in printed and "at the deal area" in printed
    c = load_config(path).calibration
    assert c.board_views >= 12 and c.reprojection_px < 1.0
    assert c.residual_deal_mm <= 1.5 and c.residual_rack_mm <= 1.5
    assert c.residual_mm > 3 * c.residual_rack_mm  # the affine map on one plane, for comparison
    model = CameraModel.from_config(load_config(path))
    assert model.source == "calibrated"
    nominal = CameraModel.nominal(CellConfig())
    assert np.abs(model.hand_eye[:3, 3] - nominal.hand_eye[:3, 3]).max() < 2.0


def test_a_board_never_seen_is_refused():
    from services.arm.calibration import BoardView, calibrate_board

    felt = np.full((960, 1280, 3), (40, 90, 50), np.uint8)
    with pytest.raises(BadRequest, match="found in 0 of 5 photos"):
        calibrate_board([BoardView(np.eye(4), felt) for _ in range(5)])


def refused_at_load(tmp_path, toml: str, match: str) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=match):
        load_config(path)


def test_a_camera_model_needs_both_its_halves(tmp_path):
    refused_at_load(tmp_path, "[calibration]\ncamera_matrix = [[800, 0, 640], [0, 800, 480], [0, 0, 1]]\n",
                    "calibration.hand_eye: the camera model needs both")
    refused_at_load(tmp_path, "[calibration]\ndistortion = [0.1, 0.2, 0.3]\n", "calibration.distortion: expected 4, 5, 8")


def table_config(**cell) -> CellConfig:
    from dataclasses import replace
    from services.core.config import DealKind

    config = CellConfig()
    return replace(config, cell=replace(config.cell, deal=DealKind.TABLE, **cell))


@pytest.fixture
def table_twin():
    from sim.twin import Twin

    twin = Twin(table_config())
    yield twin
    twin.close()


def test_the_twin_deals_face_down_anywhere_in_the_area_from_a_seed(table_twin):
    from services.core.cell import card_outline
    from sim.twin import _overlap

    assert CellConfig().cell.deal.value == "box"  # the paper's box stays the default
    cards = table_twin.deal(seed=5)
    dealt = [str(c) for c in cards]
    world = table_twin.state()["cards"]
    assert table_twin.deal(seed=5) == cards and table_twin.state()["cards"] == world
    assert {w["where"] for w in world.values()} == {"deal"}
    g = table_twin.geometry
    outlines = {c: card_outline(w["x"], w["y"], w["yaw_deg"]) for c, w in world.items()}
    assert all(g.in_deal_area(o) for o in outlines.values())
    overlaps = 0
    for k, (card, c) in enumerate(zip(dealt, cards)):  # a card lies on every earlier card it meets, one card higher
        below = [world[d]["level"] for d in dealt[:k] if _overlap(outlines[card], outlines[d])]
        assert world[card]["level"] == (1 + max(below) if below else 0)
        overlaps += bool(below)
        assert table_twin.cards[c].pose[2, 3] == pytest.approx((world[card]["level"] + 0.5) * 0.3)
    assert overlaps >= 3
    yaws = np.array([w["yaw_deg"] for w in world.values()])
    assert np.ptp(yaws % 180) > 60  # any rotation


def inset(card: dict, mm: float) -> np.ndarray:
    """A loose card's outline shrunk by ``mm`` on every side (its back's pattern, inside the border)."""
    yaw = np.radians(card["yaw_deg"])
    u, v = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    w, h = 63 / 2 - mm, 88 / 2 - mm
    c = np.array([card["x"], card["y"]])
    return np.array([c - w * u - h * v, c + w * u - h * v, c + w * u + h * v, c - w * u + h * v])


@pytest.mark.parametrize("seed", [1, 4, 9])
def test_card_backs_are_found_on_overlapping_cards_in_twin_renders(table_twin, seed, tmp_path):
    """Every card nothing covers is found whole, centre within 1.5 mm and yaw within 0.5 degrees;
    a card found whole has no card over its pattern; a covered card is seen only in part."""
    import cv2
    from services.core.cell import card_outline
    from services.core.tabletop import EDGE_MM, MISSING_MM2, find_cards
    from sim.twin import _overlap

    table_twin.deal(seed=seed)
    world = table_twin.state()["cards"]
    tcp = pose_to_matrix(table_twin.config.cell.overview_pose)
    photo = table_twin.render(table_twin.geometry.camera_frame(tcp))
    view = find_cards(photo, CameraModel.nominal(table_twin.config), tcp, table_twin.geometry)
    cv2.imwrite(str(tmp_path / "found.png"), view.picture)
    outlines = {c: card_outline(w["x"], w["y"], w["yaw_deg"]) for c, w in world.items()}
    above = {c: [d for d in world if world[d]["level"] > world[c]["level"] and _overlap(outlines[c], outlines[d])]
             for c in world}
    uncovered = {c for c in world if not above[c]}
    assert len(uncovered) >= 2 and len(view.tops) >= len(uncovered)
    matched = set()
    for found in view.tops:
        card = min(world, key=lambda c: np.hypot(world[c]["x"] - found.x, world[c]["y"] - found.y))
        w = world[card]
        assert np.hypot(w["x"] - found.x, w["y"] - found.y) < 1.5
        assert abs((found.yaw_deg - w["yaw_deg"] + 90) % 180 - 90) < 0.5
        # at most a corner, or a sliver along an edge up to 2 mm onto its pattern, under another card
        # (not told apart from a whole back)
        assert sum(cv2.intersectConvexConvex(inset(w, 3.0 + 2 * EDGE_MM).astype(np.float32),
                                             outlines[d].astype(np.float32))[0] for d in above[card]) <= MISSING_MM2
        matched.add(card)
    assert uncovered <= matched
    parts = [c for c in view.cards if not c.top]  # a card across another may show it in two parts
    assert parts and all(part.visible_mm2 < 63 * 88 for part in parts)


def table_cell(tmp_path):
    from dataclasses import replace
    from services.core.config import DealKind
    from test_conductor import cell_config

    config = cell_config(tmp_path)
    return replace(config, cell=replace(config.cell, deal=DealKind.TABLE))


@pytest.fixture
def table_round(tmp_path):
    """A cell dealing on the table, every service in this process; yields (client, picks), picks
    being every loose-card pick the twin reported (its offset from the card's centre and yaw)."""
    import json
    from contextlib import ExitStack
    from services.conductor.robot import start_cell
    from conftest import free_port

    with ExitStack() as stack:
        client = start_cell(table_cell(tmp_path), f"tcp/127.0.0.1:{free_port()}", stack)
        picks = {}
        sub = client.session.declare_subscriber("poker/t1/sim/state", lambda s: picks.update(
            {p["card"]: p for p in [json.loads(s.payload.to_bytes()).get("last_pick")] if p}))
        stack.callback(sub.undeclare)
        yield client, picks


def report_of(client) -> dict:
    import json
    from pathlib import Path

    return json.loads(Path(client.state("conductor")["report"]).read_text())


def test_a_full_table_deal_round_through_the_services(table_round, tmp_path):
    """Dealt anywhere, every card found, taken top first, racked, read, arranged and played as
    with the box, no person asked; each pick within 3 mm of its card's centre and 2 degrees of its
    yaw; every look's outlines written as a picture."""
    from services.conductor.robot import play_round
    from test_conductor import check_report

    client, picks = table_round
    state = play_round(client, seed=11, timeout_s=600)
    assert state["phase"] == "done", state.get("last_error")
    report = report_of(client)
    check_report(report, client.state("sim"))
    assert report["holds"] == []
    assert len(picks) == 13 and all(n == 2 for n in client.state("sim")["picks"].values())  # off the table, off the rack
    assert max(p["offset_mm"] for p in picks.values()) < 3.0
    assert max(abs(p["yaw_error_deg"]) for p in picks.values()) < 2.0
    assert len(list((tmp_path / "run").glob("table-*.jpg"))) >= 13


def hold_then(client, name: str, answer, timeout_s: float = 120) -> dict:
    """Wait for the round's hold ``name``, let ``answer`` (a person) act, resume; the hold."""
    from services.core.zservice import wait_until

    assert wait_until(lambda: (client.state("conductor").get("hold") or {}).get("name") == name, timeout_s, 0.1), \
        client.state("conductor")
    hold = client.state("conductor")["hold"]
    assert client.state("conductor")["phase"] == "waiting_for_person"
    answer()
    client.call("conductor", "resume", {})
    return hold


def finish(client, seed_holds: list[str]) -> dict:
    from services.core.zservice import wait_until

    assert wait_until(lambda: client.state("conductor")["phase"] == "done" and "report" in client.state("conductor"),
                      300, 0.2), client.state("conductor")
    report = report_of(client)
    assert report["every_card_placed"] and [h["name"] for h in report["holds"]] == seed_holds
    assert all(w["where"] == "play" for w in client.state("sim")["cards"].values())
    return report


def start_table_round(client, seed: int) -> None:
    from services.conductor.robot import SERVICES
    from services.core.zservice import wait_until

    assert wait_until(lambda: all(client.alive(s) for s in SERVICES), 30, 0.2)
    client.call("conductor", "start", {"seed": seed})
    assert wait_until(lambda: client.state("conductor")["phase"] == "getting", 60, 0.05)


def test_a_double_pick_holds_for_a_person_who_lays_the_cards_back(table_round):
    client, _ = table_round
    start_table_round(client, 11)
    client.call("sim", "mishap", {"kind": "double_pick"})

    def lay_back():
        world = client.state("sim")
        assert world["attached"] and world["stuck"]  # the twin knows: two cards on the cup
        for card, at in ((world["attached"], [450, -300, 10]), (world["stuck"], [600, -400, 100])):
            client.call("sim", "hand", {"card": card, "at": at})

    hold = hold_then(client, "double_pick", lay_back)
    assert "double pick" in hold["reason"] and "lay them face down in the deal area" in hold["reason"]
    finish(client, ["double_pick"])


def test_a_card_dropped_outside_the_area_holds_for_a_person(table_round):
    client, _ = table_round
    start_table_round(client, 12)
    client.call("sim", "mishap", {"kind": "drop"})
    dropped = []

    def lay_back():
        off = {c: w for c, w in client.state("sim")["cards"].items() if w["where"] == "table"}
        assert len(off) == 1
        dropped.extend(off)
        client.call("sim", "hand", {"card": dropped[0], "at": [520, -340, 45]})

    hold = hold_then(client, "card_dropped", lay_back)
    assert "outside the deal area" in hold["reason"]
    finish(client, ["card_dropped"])
    assert client.state("sim")["picks"][dropped[0]] == 3  # twice off the table, once off the rack


def test_no_card_found_in_the_area_holds_for_a_person(table_round):
    """The cards still loose are taken off the area (a person tidies up): the round does not
    guess, it asks; once they are back it goes on."""
    from services.core.zservice import wait_until

    client, _ = table_round
    start_table_round(client, 13)
    assert wait_until(lambda: client.state("conductor").get("step") == "get 4 look", 60, 0.02)
    client.call("conductor", "pause", {})
    assert wait_until(lambda: client.state("conductor")["phase"] == "paused", 60, 0.05)
    loose = [c for c, w in client.state("sim")["cards"].items() if w["where"] == "deal"]
    for k, card in enumerate(loose):
        client.call("sim", "hand", {"card": card, "at": [100 + 70 * k, -600, 0]})  # off the area
    client.call("conductor", "resume", {})

    def lay_back():
        for k, card in enumerate(loose):
            client.call("sim", "hand", {"card": card, "at": [360 + 70 * (k % 5), -420 + 110 * (k // 5), 0]})

    hold = hold_then(client, "card_not_found", lay_back)
    assert "none lies whole in the deal area" in hold["reason"]
    finish(client, [None, "card_not_found"])  # the pause, then the hold


def test_a_table_deal_goes_on_from_the_journal_after_a_conductor_restart(tmp_path):
    """The conductor stopped in the middle of the gets and started again on its journal: the round
    goes on; no card is lost and none is taken twice."""
    from contextlib import ExitStack
    from services.conductor.robot import SERVICES, start_services
    from services.conductor.service import ConductorService
    from services.core.config import ZenohConfig, ZenohMode
    from services.core.zservice import Client, open_session, wait_until
    from conftest import free_port

    config = table_cell(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,))))
        start_services(config, endpoint, stack, tuple(s for s in SERVICES if s != "conductor"))
        session = lambda: stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))))  # noqa: E731
        client = Client(session(), config.prefix)
        conductor = ConductorService(session(), config)
        start_table_round(client, 14)
        assert wait_until(lambda: client.state("conductor").get("step") == "get 5 look", 60, 0.02)
        conductor.close()
        conductor = ConductorService(session(), config)
        stack.callback(conductor.close)
        report = finish(client, [])
        assert sorted(report["read"]) == sorted(report["deal"])
        assert all(n == 2 for n in client.state("sim")["picks"].values())  # once off the table, once off the rack


def test_blending_the_approach_and_retreat_moves_brings_a_box_card_transfer_to_4_s():
    """Robot time (the twin's trajectory model: the TM joint speeds at 100 %, 200 ms ramps, none of
    them raised): the 13 gets and 13 plays of a box deal average at most 4.0 s a card transfer;
    no move into a contact blends, nor one before a grip."""
    from services.arm import skills
    from services.arm.controller import ArmController
    from services.arm.twin import TwinBackend
    from sim.twin import Twin

    config = CellConfig()
    twin = Twin(config)
    try:
        arm = ArmController(config, TwinBackend(config, twin))
        twin.deal(seed=2)
        robot = sum(arm.get_card(slot)["robot_s"] for slot in range(13))
        places = [(p, i) for p, n in (("front", 3), ("middle", 5), ("back", 5)) for i in range(n)]
        robot += sum(arm.play_card(slot, *places[slot])["robot_s"] for slot in range(13))
        assert robot / 26 <= 4.0
        assert all(twin.state()["cards"][c]["where"] == "play" for c in twin.state()["cards"])
    finally:
        twin.close()
    g = arm.geometry
    for plan in (skills.get_card(g, 3, 10), skills.play_card(g, 3, "back", 2), skills.take_loose(g, 3, 500, -350, 30)):
        moves = [step for step in plan if isinstance(step, skills.Move)]
        assert all(not m.blend for m in moves if m.label.startswith(("touch", "press", "onto")))  # contacts stop
        assert sum(bool(m.blend) for m in moves) >= 3


def test_a_table_deal_whose_overview_photo_misses_the_area_is_refused_at_load(tmp_path):
    refused_at_load(tmp_path, '[cell]\ndeal = "table"\noverview_pose = [510, -350, 150, 180, 0, 0]\n',
                    "cell.overview_pose: its photo does not show the whole deal area")
    refused_at_load(tmp_path, '[cell]\ndeal = "table"\ndeal_centre = [510, -650]\n',
                    "cell.deal_size: the deal area reaches outside the workspace")
    refused_at_load(tmp_path, '[cell]\ndeal = "pile"\n', "cell.deal: expected one of 'box', 'table'")
    path = tmp_path / "cell.toml"
    path.write_text('[cell]\ndeal = "table"\n')
    assert load_config(path).cell.deal.value == "table"


def test_an_arm_killed_mid_take_on_the_twin_is_settled_by_the_twins_world(tmp_path):
    """The arm hosting the twin killed with a loose card on its sucker: the take names no card,
    the twin's world does (the one on the sucker), so it is carried on into its slot; no card is
    lost and none taken twice."""
    from contextlib import ExitStack
    from services.core.zservice import wait_until
    from sim.twin import world_path
    from conftest import free_port
    from test_conductor import MODEL, write_config
    from test_restarts import arm_apart, attached, restart_arm_and_finish

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = write_config(tmp_path, MODEL, endpoint, '[sim]\ntime_scale = 0.05\n[cell]\ndeal = "table"\n')
    with ExitStack() as stack:
        config, procs, client, arm, dealt = arm_apart(stack, path, endpoint, 21)
        assert wait_until(lambda: client.state("conductor").get("step") == "get 4 look", 120, 0.01)
        assert wait_until(lambda: attached(world_path(config)) is not None, 60, 0.002)
        restart_arm_and_finish(procs, arm, path, config, client, dealt, "get 4")


def test_the_board_calibration_through_a_running_cell(tmp_path, capsys):
    """``calibrate --board --connect``: the running cell's arm moves and its camera photographs a
    board a person laid on the deal area (here the twin's, through the arm, sim and camera services)."""
    import cv2
    from contextlib import ExitStack
    from services.arm.calibration import board_image, board_size_mm
    from services.arm.cli import main
    from services.arm.service import ArmService
    from services.camera.service import CameraService
    from services.core.config import ZenohConfig, ZenohMode
    from services.core.zservice import open_session
    from sim.service import SimService
    from sim.twin import Twin
    from conftest import free_port

    path = tmp_path / "cell.toml"
    path.write_text(f'table = "t1"\n[conductor]\njournal = "{tmp_path / "j.sqlite"}"\n')
    config = load_config(path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,))))
        session = lambda: stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))))  # noqa: E731
        twin = Twin(config)
        stack.callback(twin.close)
        pose = np.eye(4)
        pose[:3, 3] = (*config.cell.deal_centre, 0.1)
        twin.add_board(pose, cv2.cvtColor(board_image(), cv2.COLOR_GRAY2BGR), board_size_mm())  # the person's board
        for service in (ArmService(session(), config, twin), SimService(session(), config, twin),
                        CameraService(session(), config)):
            stack.callback(service.close)
        assert main(["calibrate", "--board", "--connect", endpoint, "--config", str(path)]) == 0
    assert "residuals in mm need marks" in capsys.readouterr().out
    c = load_config(path).calibration
    assert c.board_views >= 12 and c.reprojection_px < 1.0 and not c.camera_to_base
    model, nominal = CameraModel.from_config(load_config(path)), CameraModel.nominal(config)
    tcp = pose_to_matrix(config.cell.overview_pose)
    corners = np.array([[x, y, 0.0] for x in (330, 690) for y in (-470, -230)])
    assert np.abs(model.project(corners, tcp) - nominal.project(corners, tcp)).max() < 3.0  # pixels
