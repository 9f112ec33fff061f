"""The operator's page (poker-view) in a real browser: headless Chromium from Debian's packages,
driven by Playwright, against a real cell on the twin over real Zenoh sessions."""
from __future__ import annotations

import json
import re
import shutil
import urllib.error
import urllib.request
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import pytest
from playwright.sync_api import expect, sync_playwright

from services.conductor.robot import SERVICES, start_cell
from services.conductor.round import expected_places
from services.core.config import CellConfig, ViewConfig, ZenohConfig, ZenohMode, load_config
from services.core.zservice import Client, open_session, wait_until
from services.detector.inference import SHIPPED_DECKS_RACK_MODEL
from conftest import ROOT, free_port

CHROMIUM = shutil.which("chromium")
ROWS = ("front", "middle", "back")
ROUND_S = 240_000  # ms: how long a page may wait for a round on the twin to reach a phase
# Playwright's own waits must end before pytest-timeout's: its SIGALRM raised inside Playwright's
# event loop leaves the connection stuck, and the test's teardown (closing the context) then hangs
# for ever instead of failing (one CI run in session 14)
pytestmark = pytest.mark.timeout(900)
TOKEN = "a-token-of-the-operator-0123"


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("needs Debian's chromium (.ci/run installs it)")
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM)
        yield chromium
        chromium.close()


def blind_model(path: Path) -> Path:
    """A detector that reads nothing: the round then asks a person for the cards."""
    import torch

    from services.detector.model import CornerNet
    from services.detector.train import export_onnx

    torch.manual_seed(0)
    return export_onnx(CornerNet(), path)


def cell_config(tmp_path: Path, blind: bool = False, view: ViewConfig | None = None, time_scale: float = 0.0,
                **conductor) -> CellConfig:
    config = load_config(ROOT / "configs/sim.toml")
    model = blind_model(tmp_path / "blind.onnx") if blind else SHIPPED_DECKS_RACK_MODEL
    return replace(config, detector=replace(config.detector, model=str(model), annotated_dir=str(tmp_path / "det")),
                   conductor=replace(config.conductor, journal=str(tmp_path / "journal.sqlite"),
                                     out_dir=str(tmp_path / "run"), **conductor),
                   sim=replace(config.sim, time_scale=time_scale), view=view or ViewConfig(port=free_port()))


def start(config: CellConfig, stack: ExitStack, services=(*SERVICES, "view")) -> Client:
    client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack, services)
    assert wait_until(lambda: all(client.alive(s) for s in services), 30)
    return client


@pytest.fixture
def pages(browser):
    """``open(url)``: a page of a browser context of this test's own, open and connected; no page
    may have thrown by the end."""
    context = browser.new_context(viewport={"width": 1400, "height": 1200})
    errors: list = []

    def open_page(url: str):
        page = context.new_page()
        page.on("pageerror", errors.append)
        page.goto(url)
        expect(page.locator("#link")).to_have_attribute("data-link", "live")
        return page

    yield open_page
    context.close()
    assert errors == []


def phase_is(page, phase: str, timeout: float = ROUND_S) -> None:
    expect(page.locator("#phase")).to_have_attribute("data-phase", phase, timeout=timeout)


def shot(page, tmp_path: Path, name: str) -> None:
    page.screenshot(path=str(tmp_path / "screens" / f"{name}.png"), full_page=True)


def cards_of(page, selector: str) -> list[str]:
    return page.locator(selector).evaluate_all("els => els.map(e => e.dataset.card)")


def first_seen(phases: list[str]) -> list[str]:
    """Each phase once, where it first appeared; the conductor's "idle" as a new round begins left out."""
    return [p for p in dict.fromkeys(phases) if p != "idle"]


def post_from_page(page, path: str, body: dict) -> dict:
    """A control sent by the page's own script, as a click would send it: its status and reply."""
    return page.evaluate("""async ([path, body]) => {
        const r = await fetch(path, {method: "POST", headers: {"Content-Type": "application/json"},
                                     body: JSON.stringify(body)});
        return {status: r.status, ...(await r.json())};
    }""", [path, body])


def check_hands(page, arrangement: dict, scope: str = "#chosen") -> None:
    for row in ROWS:
        expect(page.locator(f'{scope} .hand[data-row="{row}"] .card')).to_have_count(len(arrangement[row]))
        assert cards_of(page, f'{scope} .hand[data-row="{row}"] .card') == arrangement[row]
    assert float(page.locator(f"{scope} .points").get_attribute("data-points")) == arrangement["expected_points"]


def check_world(client: Client, arrangement: dict) -> None:
    world = client.state("sim")["cards"]
    for card, where in expected_places(arrangement).items():
        assert world[card] == where


def test_a_full_round_watched_on_the_page(tmp_path, pages):
    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start(config, stack)
        page = pages(config.view.url)
        page.click('[data-control="stream"]')
        expect(page.locator('[data-control="stream"]')).to_contain_text("on")
        page.wait_for_function("window.__view.shown.camera > 0", timeout=60_000)
        page.fill("#seed", "7")
        page.click('[data-control="start"]')
        shot(page, tmp_path, "round-started")
        expect(page.locator("#phase")).to_have_attribute("data-phase", re.compile("done|waiting_for_person|failed"),
                                                         timeout=ROUND_S)
        assert page.get_attribute("#phase", "data-phase") == "done", page.inner_text("#round")  # misread: the model
        assert wait_until(lambda: "report" in client.state("conductor"), 30)
        report = json.loads(Path(client.state("conductor")["report"]).read_text())
        phases = page.evaluate("window.__view.phaseLog.map(e => e.phase)")
        assert first_seen(phases)[:6] == ["dealing", "getting", "photo", "detecting", "arranging", "playing"]
        assert phases[-1] == "done" and "waiting_for_person" not in phases, phases
        for slot, card in enumerate(report["read"]):
            expect(page.locator(f'#slots .slot[data-slot="{slot}"]')).to_have_attribute("data-card", card)
        check_hands(page, report["arrangement"])
        expect(page.locator("#greedy .hand .card")).to_have_count(13)
        expect(page.locator("#timeline li[data-status='pending']")).to_have_count(0)
        assert "s robot" in page.inner_text('#timeline li[data-step="playing"]')
        expect(page.locator("#progress-text")).to_contain_text("29/29")
        expect(page.locator("#annotated")).to_be_visible()
        expect(page.locator("#read-photo")).to_be_visible()
        expect(page.locator("#camera")).to_be_visible()
        expect(page.locator('#past-table tr[data-round="1"]')).to_contain_text("done")
        assert request(config.view.url + "api/rounds/1/round.json") == (200, report)
        page.click('#past-table button[data-past="1"]')
        check_hands(page, report["arrangement"], "#past-detail")
        assert "J1" in page.inner_text('#arm-table tr[data-field="joints"]')
        shot(page, tmp_path, "round-done")


def test_an_unread_rack_is_read_by_hand_in_the_page(tmp_path, pages):
    config = cell_config(tmp_path, blind=True, photo_attempts=1)
    with ExitStack() as stack:
        client = start(config, stack)
        dealt = client.call("sim", "deal", {"seed": 3})["dealt"]
        by_slot = [dealt[12 - s] for s in range(13)]  # the last card dealt was taken first
        page = pages(config.view.url)
        page.fill("#cards", " ".join(dealt))
        page.click('[data-control="deal"]')
        expect(page.locator("#manual")).to_be_visible(timeout=ROUND_S)
        expect(page.locator("#hold")).to_contain_text("could not be read")
        pickers = page.locator("#pickers select")
        for slot, card in enumerate(by_slot):
            pickers.nth(slot).select_option(card)
        pickers.nth(1).select_option(by_slot[0])
        expect(page.locator("#manual-check")).to_contain_text(f"{by_slot[0]} is chosen twice: slots 0 and 1")
        expect(page.locator('[data-control="manual"]')).to_be_disabled()
        shot(page, tmp_path, "manual-read-refused-in-page")
        refused = post_from_page(page, "/api/confirm", {"read": by_slot[:12]})
        assert refused["status"] == 400 and "expected 13 cards, got 12" in refused["message"]
        pickers.nth(1).select_option(by_slot[1])
        expect(page.locator("#manual-check")).to_contain_text("ready to send")
        shot(page, tmp_path, "manual-read")
        page.click('[data-control="manual"]')
        phase_is(page, "done")
        for slot, card in enumerate(by_slot):
            expect(page.locator(f'#slots .slot[data-slot="{slot}"]')).to_have_attribute("data-card", card)
        expect(page.locator('#slots .slot[data-slot="0"] .conf')).to_have_text("by hand")
        arrangement = client.state("conductor")["arrangement"]
        assert sorted(arrangement["slots"]) == sorted(by_slot)
        check_hands(page, arrangement)
        check_world(client, arrangement)
        shot(page, tmp_path, "manual-read-done")


def test_confirm_pause_and_resume_from_the_page(tmp_path, pages):
    config = cell_config(tmp_path, blind=True, time_scale=0.05, photo_attempts=1, confirm=True)
    with ExitStack() as stack:
        client = start(config, stack)
        dealt = client.call("sim", "deal", {"seed": 4})["dealt"]
        page = pages(config.view.url)
        page.fill("#cards", " ".join(dealt))
        page.click('[data-control="deal"]')
        phase_is(page, "getting")
        page.click('[data-control="pause"]')
        phase_is(page, "paused")
        expect(page.locator("#hold")).to_contain_text("paused by a person")
        expect(page.locator('[data-control="pause"]')).to_be_disabled()
        shot(page, tmp_path, "paused")
        held = sum(e["where"] == "rack" for e in client.state("conductor")["cards"])
        page.click('[data-control="resume"]')
        expect(page.locator("#manual")).to_be_visible(timeout=ROUND_S)
        assert held < 13 and "paused" in page.evaluate("window.__view.phaseLog.map(e => e.phase)")
        client.call("conductor", "confirm", {"read": [dealt[12 - s] for s in range(13)]})
        phase_is(page, "confirming")
        expect(page.locator("#hold")).to_contain_text("confirm the hands")
        check_hands(page, client.state("conductor")["arrangement"])
        shot(page, tmp_path, "confirming")
        assert not any(e["where"] == "play" for e in client.state("conductor")["cards"])
        page.click('[data-control="confirm"]')
        phase_is(page, "done")
        check_world(client, client.state("conductor")["arrangement"])


def test_a_read_only_viewer_sees_everything_and_cannot_steer(tmp_path, pages):
    """Bound to 127.0.0.2 (not 127.0.0.1) with a token: the operator who opens the page with the
    token steers; a viewer without it watches the same round and can change nothing."""
    view = ViewConfig(host="127.0.0.2", port=free_port(), token=TOKEN)
    config = cell_config(tmp_path, blind=True, photo_attempts=1, view=view)
    with ExitStack() as stack:
        client = start(config, stack)
        dealt = client.call("sim", "deal", {"seed": 5})["dealt"]
        viewer = pages(view.url)
        operator = pages(f"{view.url}#token={TOKEN}")
        expect(viewer.locator("#access")).to_have_text("read-only")
        expect(operator.locator("#access")).to_have_text("controls")
        operator.fill("#cards", " ".join(dealt))
        operator.click('[data-control="deal"]')
        expect(viewer.locator("#manual")).to_be_visible(timeout=ROUND_S)
        expect(viewer.locator("#pickers select").first).to_be_disabled()
        for control in ("start", "deal", "pause", "resume", "abort", "confirm", "clear_fault", "stream", "manual"):
            expect(viewer.locator(f'[data-control="{control}"]')).to_be_disabled()
        expect(operator.locator('[data-control="resume"]')).to_be_enabled()
        refused = post_from_page(viewer, "/api/abort", {})
        assert refused["status"] == 403 and refused["error"] == "forbidden" and "token" in refused["message"]
        shot(viewer, tmp_path, "read-only-waiting")
        client.call("conductor", "confirm", {"read": [dealt[12 - s] for s in range(13)]})
        phase_is(viewer, "done")
        check_hands(viewer, client.state("conductor")["arrangement"])
        expect(viewer.locator("#greedy .hand .card")).to_have_count(13)
        expect(viewer.locator('[data-control="start"]')).to_be_disabled()
        expect(operator.locator('[data-control="start"]')).to_be_enabled()
        shot(viewer, tmp_path, "read-only-done")


def test_the_page_shows_dead_services_and_reconnects_to_a_restarted_view(tmp_path, pages):
    from services.strategy.service import StrategyService
    from services.view.service import ViewService

    config = cell_config(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        start_cell(config, endpoint, stack, services=())

        def session():
            return stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))))

        def chip(name: str):
            return page.locator(f'#services li[data-service="{name}"]')

        view, strategy = ViewService(session(), config), StrategyService(session(), config)
        page = pages(config.view.url)
        expect(chip("strategy")).to_have_attribute("data-alive", "true")
        expect(chip("arm")).to_have_attribute("data-alive", "false")
        strategy.close()
        expect(chip("strategy")).to_have_attribute("data-alive", "false")
        view.close()
        expect(page.locator("#link")).to_have_attribute("data-link", "reconnecting")
        shot(page, tmp_path, "view-gone")
        view = ViewService(session(), config)
        stack.callback(view.close)
        expect(page.locator("#link")).to_have_attribute("data-link", "live", timeout=20_000)
        stack.callback(StrategyService(session(), config).close)
        expect(chip("strategy")).to_have_attribute("data-alive", "true")


def test_an_arm_fault_is_shown_and_cleared_from_the_page(tmp_path, pages):
    from services.arm.service import ArmService

    config = cell_config(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        start_cell(config, endpoint, stack, services=("view",))
        arm = ArmService(stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,)))), config)
        stack.callback(arm.close)
        page = pages(config.view.url)
        fault = page.locator('#arm-table tr[data-field="fault"] td')
        expect(fault).to_have_text("none")
        arm.backend.fault = "emergency stop pressed"  # what the twin's controller reports after an e-stop
        arm.controller.notify()
        expect(fault).to_have_text("emergency stop pressed")
        shot(page, tmp_path, "arm-fault")
        page.click('[data-control="clear_fault"]')
        expect(fault).to_have_text("none")
        expect(page.locator('[data-control="clear_fault"]')).to_be_disabled()


def request(url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as reply:
            return reply.status, json.loads(reply.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def test_bad_requests_get_clear_errors_and_strangers_are_refused(tmp_path):
    from services.view.service import ViewService

    config = cell_config(tmp_path)
    with ExitStack() as stack:
        client = start(config, stack, services=("conductor", "view"))
        api = config.view.url + "api/"

        def post(path: str, body, headers: dict | None = None) -> tuple[int, str]:
            data = body if isinstance(body, bytes) else json.dumps(body).encode()
            status, reply = request(api + path, "POST", data, {"Content-Type": "application/json", **(headers or {})})
            return status, reply.get("message", "")

        thirteen = ["AS", "KS", "QS", "JS", "10S", "2H", "2D", "7C", "7D", "9H", "4C", "5C", "8S"]
        assert post("start", {"seed": 1, "cards": thirteen}) == (400, "give 'seed' or 'cards', not both")
        assert post("start", {"sed": 1})[1].startswith("sed: unknown key")
        assert post("start", {"cards": ["AS"] * 13}) == (400, "card AS is given twice")
        assert post("start", {"seed": -1}) == (400, "seed: expected at least 0, got -1")
        assert post("confirm", {"read": thirteen[:12]}) == (400, "expected 13 cards, got 12")
        assert post("stream", {"hz": 99}) == (400, "hz: expected at least 0 and at most 30, got 99")
        assert "not valid JSON" in post("start", b"{not json")[1]
        assert post("pause", {"now": True})[1].startswith("now: unknown key")
        assert request(api + "start", "POST", b'{"seed": 1}', {"Content-Type": "text/plain"})[0] == 415
        status, message = post("pause", {})
        assert status == 409 and "no round" in message  # the conductor's own answer, passed on
        assert post("clear_fault", {})[0] == 503
        status, message = post("pause", {}, {"Origin": "http://evil.example"})
        assert status == 403 and "from http://evil.example is refused" in message
        status, reply = request(api + "access", headers={"Host": "evil.example:80"})
        assert status == 403 and "not this page's address" in reply["message"]
        assert request(api + "rounds") == (200, [])
        assert request(api + "rounds/99/round.json") == (404, {"error": "not_found", "message": "no round 99 in the journal"})
        assert request(api + "pause")[0] == 405
        assert request(config.view.url + "pictures/camera.jpg")[1]["message"] == "no camera picture yet"

        elsewhere = replace(config, view=ViewConfig(host="127.0.0.2", port=free_port()))
        stack.callback(ViewService(client.session, elsewhere).close)
        status, access = request(elsewhere.view.url + "api/access")
        assert status == 200 and not access["controls"] and "read-only" in access["why"]
        status, reply = request(elsewhere.view.url + "api/pause", "POST", b"", {"Authorization": "Bearer guessed-guessed-guessed"})
        assert status == 403 and "view.token is not set" in reply["message"]


@pytest.mark.parametrize("toml, message", [
    ('[view]\ntoken = "short"\n', "view.token: expected at least 16 printable characters"),
    ("[view]\nport = 0\n", "view.port: expected at least 1 and at most 65535, got 0"),
    ('[view]\nhost = ""\n', "view.host: expected an address or host name to bind"),
    ("[view]\nread_only = true\n", "view.read_only: unknown key"),
])
def test_a_bad_view_section_stops_at_load_naming_the_key(tmp_path, toml, message):
    from services.core.errors import ConfigError

    path = tmp_path / "cell.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert message in str(err.value)


def test_a_taken_port_is_one_line_naming_it(tmp_path):
    import socket

    from services.core.errors import ConfigError
    from services.view.app import make_app
    from services.view.hub import Hub
    from services.core.web import WebServer

    with socket.create_server(("127.0.0.1", 0)) as taken:
        view = ViewConfig(port=taken.getsockname()[1])
        with pytest.raises(ConfigError) as err:
            WebServer(make_app(Hub(), None, CellConfig(view=view)), view.host, view.port, "view.host, view.port")
    assert str(err.value) == f"view.host, view.port: cannot listen on 127.0.0.1:{view.port}: Address already in use"
