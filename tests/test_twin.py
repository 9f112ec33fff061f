"""The simulated cell: kinematics, the URDF, the sucker, and the arm and camera services over Zenoh."""
from __future__ import annotations

import numpy as np
import pybullet
import pytest

from services.arm.kinematics import JOINT_LIMITS, forward, forward_pose, inverse, inverse_all
from services.core.poses import matrix_to_pose, pose_to_matrix
from services.core.cards import parse_cards
from services.core.cell import Geometry
from services.core.config import CellConfig
from services.core.errors import BadRequest, RemoteError
from services.core.zservice import Binary, Client, wait_until


def test_forward_kinematics_at_zero_matches_the_datasheet():
    pose = forward_pose([0] * 6)
    assert np.allclose(pose[:3], [0, -235.45, 1091.7], atol=1e-6) and abs(pose[3] - 90) < 1e-9


def test_closed_form_inverse_on_thousands_of_poses():
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(3000):
        q = rng.uniform(-JOINT_LIMITS, JOINT_LIMITS) * 0.9
        T = forward(q)
        solutions = inverse_all(T)
        assert solutions, q
        worst = max(worst, max(np.abs(forward(s)[:3, 3] - T[:3, 3]).max() for s in solutions))
        assert min(np.abs((s - q + 180) % 360 - 180).max() for s in solutions) < 1e-6  # the original is among them
    assert worst < 0.1  # mm


def test_inverse_picks_the_branch_nearest_the_current_joints():
    q = np.array([10.0, -20.0, 100.0, -30.0, 80.0, 20.0])
    pose = forward_pose(q)
    assert np.allclose(inverse(pose, q + 3.0), q, atol=1e-6)
    assert inverse([5000, 0, 0, 0, 0, 0], q) is None


def test_pose_round_trip_including_gimbal_lock():
    for pose in ([100, 610, 250, 125, 0, 45], [1, 2, 3, 180, 0, 0], [0, 0, 0, 0, 90, 30]):
        assert np.allclose(pose_to_matrix(matrix_to_pose(pose_to_matrix(pose))), pose_to_matrix(pose), atol=1e-9)


def test_urdf_forward_kinematics_equals_the_dh_chain(tmp_path):
    from sim.urdf import write_urdf

    client = pybullet.connect(pybullet.DIRECT)
    try:
        robot = pybullet.loadURDF(str(write_urdf(tmp_path / "tm5.urdf")), useFixedBase=True, physicsClientId=client)
        names = [pybullet.getJointInfo(robot, i, physicsClientId=client)[12] for i in range(8)]
        flange = names.index(b"flange")
        rng = np.random.default_rng(1)
        for _ in range(200):
            q = rng.uniform(-JOINT_LIMITS, JOINT_LIMITS)
            for i in range(6):
                pybullet.resetJointState(robot, i, np.radians(q[i]), physicsClientId=client)
            state = pybullet.getLinkState(robot, flange, computeForwardKinematics=True, physicsClientId=client)
            R = np.array(pybullet.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            T = forward(q)
            assert np.allclose(np.array(state[4]) * 1000, T[:3, 3], atol=0.01)
            assert np.allclose(R, T[:3, :3], atol=1e-5)
    finally:
        pybullet.disconnect(client)


@pytest.fixture
def twin():
    from sim.twin import Twin

    t = Twin(CellConfig())
    yield t
    t.close()


def test_sucker_takes_only_the_top_card_and_squirts_it_off(twin):
    from services.core.config import CellConfig as C
    from services.arm.kinematics import Tool

    cards = twin.deal(parse_cards("AS KS QS JS 10S 9S 8S 7S 6S 5S 4S 3S 2S".split()))
    g, tool = Geometry(C().cell), Tool(C().cell.tool)
    touch = matrix_to_pose(g.box_touch(13))
    twin.set_joints(inverse(touch, [0, 0, 90, 0, 90, 0], tool))
    assert twin.grip(False) == "none"  # opening without squeezing first makes no suction
    twin.grip(True)
    assert twin.grip(False) == f"picked {cards[-1]}"  # the top card only
    assert twin.state()["cards"][str(cards[-1])]["where"] == "cup"
    twin.set_joints(inverse(matrix_to_pose(g.slot_touch(4)), twin.joints, tool))
    assert twin.grip(True) == f"released {cards[-1]} to rack"
    assert twin.state()["cards"][str(cards[-1])] == {"where": "rack", "slot": 4}


def test_a_dealt_photo_shows_every_upper_index(twin):
    from services.core.config import CellConfig as C

    config = C()
    g = Geometry(config.cell)
    cards = twin.deal(seed=11)
    twin.fill_rack(cards)
    camera = g.camera_at_photo
    image = twin.render(camera)
    assert image.shape == (config.camera.intrinsics.height, config.camera.intrinsics.width, 3)
    seen = twin.segmentation(camera)
    for slot, (u, v) in enumerate(g.slot_index_pixels(config.camera.intrinsics)):
        assert 0 <= u < image.shape[1] and 0 <= v < image.shape[0], slot
        assert seen[int(v), int(u)] == twin.body_of(cards[slot]), f"slot {slot}'s index is hidden"
    lower = g.slot_card(0)[:3, :3] @ np.array([63 / 2 - 6.5, -88 / 2 + 9.5, 0]) + g.slot_card(0)[:3, 3]
    u, v = g.project(lower[None], config.camera.intrinsics)[0]
    assert seen[int(v), int(u)] != twin.body_of(cards[0])  # the lower index is behind the board


@pytest.fixture
def cell(sessions):
    """The arm service (hosting the twin) and the camera service, each on its own session."""
    from services.arm.service import ArmService
    from services.camera.service import CameraService

    config = CellConfig()
    arm = ArmService(sessions(), config)
    camera = CameraService(sessions(), config)
    client = Client(sessions(), config.prefix)
    assert wait_until(lambda: client.alive("arm") and client.alive("camera") and client.alive("sim"), 5)
    yield client, arm
    camera.close()
    arm.close()


def test_a_round_of_card_moves_over_zenoh(cell):
    client, _ = cell
    dealt = client.call("sim", "deal", {"seed": 42})["dealt"]
    assert all(v["where"] == "box" for v in client.state("sim")["cards"].values())
    for slot in range(13):
        reply = client.call("arm", "get_card", {"slot": slot}, timeout=30)
        assert reply["events"][0] == f"picked {dealt[12 - slot]}"
    state = client.state("sim")["cards"]
    assert {state[dealt[12 - s]]["slot"] for s in range(13)} == set(range(13))
    client.call("arm", "photo_pose", timeout=30)
    photo = client.call("camera", "capture", timeout=30)
    assert isinstance(photo, Binary) and photo.encoding == "image/jpeg" and photo.meta["width"] == 1280
    order = [("front", 3), ("middle", 5), ("back", 5)]
    targets, slot = {}, 0
    for place, n in order:
        for index in range(n):
            client.call("arm", "play_card", {"slot": slot, "place": place, "index": index}, timeout=30)
            targets[dealt[12 - slot]] = {"where": "play", "place": place, "index": index}
            slot += 1
    assert client.state("sim")["cards"] == targets
    arm_state = client.state("arm")
    assert arm_state["robot_time_s"] > 60 and not arm_state["busy"] and arm_state["fault"] is None


def test_the_arm_state_is_published_in_the_order_it_was_made(cell):
    """States are made on the command's thread and on others (as the Modbus watcher does): one
    made earlier must never be published after a newer one, so robot time never goes back."""
    import json
    import threading

    client, arm = cell
    times, stop = [], threading.Event()
    sub = client.session.declare_subscriber("poker/t1/arm/state",
                                            lambda s: times.append(json.loads(s.payload.to_bytes())["robot_time_s"]))

    def hammer():
        while not stop.is_set():
            arm.controller.notify()
    others = [threading.Thread(target=hammer) for _ in range(2)]
    for t in others:
        t.start()
    for k in range(40):
        arm.controller.move_pose([300.0 + 20 * (k % 2), 100.0, 400.0, 180.0, 0.0, 90.0])
    stop.set()
    for t in others:
        t.join()
    final = arm.controller.state()["robot_time_s"]
    assert wait_until(lambda: times and times[-1] == final, 5)
    assert all(a <= b for a, b in zip(times, times[1:]))
    sub.undeclare()


def test_out_of_envelope_moves_are_refused_without_motion(cell):
    client, _ = cell
    before = client.state("arm")
    for pose, why in (([2000, 0, 300, 180, 0, 0], "outside the workspace"), ([400, 0, -50, 180, 0, 0], "below the table"),
                      ([850, 700, 900, 180, 0, 0], "reach")):
        with pytest.raises(RemoteError) as err:
            client.call("arm", "move", {"pose": pose})
        assert err.value.code == "unreachable_pose" and why in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("arm", "move", {"joints": [0, 0, 0, 0, 0, 400]})
    assert err.value.code == "unreachable_pose" and "J6" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("arm", "move", {"pose": [400, 0, 300, 180, 0, 0], "joints": [0] * 6})
    assert err.value.code == "bad_request"
    after = client.state("arm")
    assert after["joints"] == before["joints"] and after["robot_time_s"] == before["robot_time_s"]


def test_a_failed_pick_is_an_error_of_the_skill(cell):
    client, _ = cell
    client.call("sim", "deal", {"seed": 1})
    with pytest.raises(RemoteError) as err:  # slot 3 of the rack is empty
        client.call("arm", "play_card", {"slot": 3, "place": "front", "index": 0}, timeout=30)
    assert err.value.code == "skill_failed" and "picked" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("sim", "deal", {"cards": ["AS"] * 13})
    assert err.value.code == "bad_request" and "AS is given twice" in err.value.message


def test_camera_to_base_from_three_points_is_exact_and_least_squares_reports_residual():
    from services.arm.calibration import fit

    T = np.array([[0.4, -0.1, 120.0], [0.05, 0.38, -40.0], [0, 0, 1]])
    pixels = np.array([[100.0, 100.0], [900.0, 120.0], [500.0, 700.0], [300.0, 400.0]])
    base = (np.c_[pixels, np.ones(4)] @ T.T)[:, :2]
    exact = fit(pixels[:3], base[:3])
    assert np.allclose(exact.T, T) and exact.residual_mm < 1e-9
    noisy = base + [[0.5, 0], [0, -0.5], [-0.5, 0], [0, 0.5]]
    assert 0.1 < fit(pixels, noisy).residual_mm < 1.0
    with pytest.raises(BadRequest, match="at least 3"):
        fit(pixels[:2], base[:2])
    with pytest.raises(BadRequest, match="collinear"):
        fit([[0, 0], [1, 1], [2, 2]], base[:3])


def test_calibrate_on_the_twin_stores_the_transform(tmp_path):
    from services.arm.cli import main
    from services.core.config import load_config

    path = tmp_path / "cell.toml"
    path.write_text('table = "t1"\n')
    assert main(["calibrate", "--config", str(path)]) == 0
    config = load_config(path)
    assert config.calibration.points == 6 and config.calibration.residual_mm < 15
    g = Geometry(config.cell)
    T = np.array(config.calibration.camera_to_base)
    for slot in (1, 8):  # a point the fit did not use maps close to where it is
        centre = g.slot_card(slot)[:3, 3]
        u, v = g.project(centre[None], config.camera.intrinsics)[0]
        assert np.linalg.norm((T @ [u, v, 1])[:2] - centre[:2]) < 20


PREVIEW_AFTER_EVERY_MOVE = """
import numpy as np
from services.arm.controller import ArmController
from services.arm.twin import TwinBackend
from services.core.config import CellConfig
backend = TwinBackend(CellConfig())
move = backend.move_joints
def move_and_preview(joints, speed_percent, blend_percent=0):
    duration = move(joints, speed_percent, blend_percent)
    backend.twin.render(size=0.25)
    return duration
backend.move_joints = move_and_preview
backend.twin.deal(seed=4)
arm = ArmController(CellConfig(), backend)
for slot in range(13):
    arm.get_card(slot)
print("previews", backend.twin.cards and "done")
"""


def test_a_preview_renders_at_every_pose_of_the_arm_getting_13_cards():
    """A stream preview is rendered after every move of 13 get-cards (seed 4). TinyRenderer hung
    for ever, holding the GIL (so no pytest timeout fires), on the pose where the cup leaves slot
    12 with six cards 0.1 mm from the camera's plane; the render now moves such a camera 1 mm
    back. In a child process, so a hang is a failure here, not a stuck test run."""
    import subprocess
    import sys

    from sim.twin import PLANE_CLEARANCE_MM, _clear_of_planes

    done = subprocess.run([sys.executable, "-c", PREVIEW_AFTER_EVERY_MOVE], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0 and "previews done" in done.stdout, done.stderr[-2000:]
    camera, card = np.eye(4), np.eye(4)
    card[:3, 3] = (100.0, 0.0, 0.1)  # a card beside the view, its plane 0.1 mm in front of the lens
    moved = _clear_of_planes(camera, [card])
    assert np.allclose(moved[:3, 3], (0, 0, -2 * PLANE_CLEARANCE_MM)) and np.allclose(moved[:3, :3], np.eye(3))
    card[:3, 3] = (100.0, 0.0, 5.0)
    assert _clear_of_planes(camera, [card]) is camera
