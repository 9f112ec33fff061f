"""The service spine: Zenoh helper, client errors, router across processes, zenoh CLI, config."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass

import pytest

from services.core.errors import NoSuchService, RemoteError, Timeout, UnreachablePose
from services.core.zservice import Client, Service, wait_until
from conftest import ROOT, python_command

PREFIX = "poker/test"


@dataclass(frozen=True)
class MoveRequest:
    x: float
    speed: int = 50


def make_demo(session):
    service = Service(session, PREFIX, "demo")
    calls = []

    def move(request: MoveRequest):
        calls.append(request)
        if request.x > 1000:
            raise UnreachablePose(f"x={request.x} mm is outside the workspace")
        service.update_state(x=request.x)
        return {"moved_to": request.x, "speed": request.speed}

    def crash():
        raise ZeroDivisionError("boom")

    def slow():
        time.sleep(2.0)
        return {}

    service.command("move", move, MoveRequest)
    service.command("crash", crash)
    service.command("slow", slow)
    service.update_state(x=0.0)
    return service, calls


def test_state_command_and_errors(sessions):
    service, calls = make_demo(sessions())
    client = Client(sessions(), PREFIX)
    assert wait_until(lambda: client.alive("demo"), 3)

    assert client.state("demo") == {"x": 0.0}
    assert client.call("demo", "move", {"x": 12.5}) == {"moved_to": 12.5, "speed": 50}
    assert client.state("demo") == {"x": 12.5}

    with pytest.raises(RemoteError) as err:
        client.call("demo", "move", {"x": "far"})
    assert err.value.code == "bad_request" and "x" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("demo", "move", {"x": 1, "colour": "red"})
    assert err.value.code == "bad_request" and "colour" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("demo", "move", {})
    assert err.value.code == "bad_request" and "missing" in err.value.message
    with pytest.raises(RemoteError) as err:
        client.call("demo", "move", {"x": 5000})
    assert err.value.code == "unreachable_pose"
    with pytest.raises(RemoteError) as err:
        client.call("demo", "crash")
    assert err.value.code == "internal" and "boom" in err.value.message

    # bad JSON, sent raw
    replies = list(client.session.get(f"{PREFIX}/demo/@cmd/move", payload=b"{not json", timeout=2))
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == "bad_request" and "JSON" in body["message"]

    # the service survived all of that
    assert client.call("demo", "move", {"x": 3, "speed": 10}) == {"moved_to": 3.0, "speed": 10}
    assert len(calls) == 3  # only the well-formed requests reached the handler
    service.close()


def test_state_published_on_change(sessions):
    # the watcher subscribes first: the service's first state, put as it starts, could otherwise still
    # be on its way through the router when the subscription arrives, and be seen or not
    watcher = sessions()
    seen = []
    sub = watcher.declare_subscriber(f"{PREFIX}/demo/state", lambda s: seen.append(json.loads(s.payload.to_bytes())))
    time.sleep(0.3)
    service, _ = make_demo(sessions())
    assert wait_until(lambda: len(seen) >= 1, 3)
    service.update_state(x=1.0)
    service.update_state(x=1.0)  # no change: no publication
    service.update_state(x=2.0)
    assert wait_until(lambda: len(seen) >= 3, 3)
    time.sleep(0.2)
    assert seen == [{"x": 0.0}, {"x": 1.0}, {"x": 2.0}]
    sub.undeclare()
    service.close()


def test_state_is_a_snapshot_of_what_was_published(sessions):
    """The owner goes on mutating its nested objects (as the round does with its cards and
    timings): a query shows what was published, and a later update of the same object publishes."""
    service = Service(sessions(), PREFIX, "nested")
    client = Client(sessions(), PREFIX)
    cards = [{"card": None, "where": "box"} for _ in range(13)]
    timings = {"deal": {"wall_s": 0.1}}
    service.update_state(cards=cards, timings=timings)
    cards[0]["where"] = "rack"
    timings["get_cards"] = {"wall_s": 0.2}
    assert wait_until(lambda: client.alive("nested"), 3)
    shown = client.state("nested")
    assert shown["cards"][0]["where"] == "box" and list(shown["timings"]) == ["deal"]
    service.update_state(cards=cards, timings=timings)
    shown = client.state("nested")
    assert shown["cards"][0]["where"] == "rack" and list(shown["timings"]) == ["deal", "get_cards"]
    service.close()


def test_publications_reach_subscribers_in_the_order_they_were_made(sessions):
    """Two threads update one service's state; each published state must extend the one before."""
    service = Service(sessions(), PREFIX, "order", {"a": 0, "b": 0})
    seen = []
    sub = sessions().declare_subscriber(f"{PREFIX}/order/state", lambda s: seen.append(json.loads(s.payload.to_bytes())))
    time.sleep(0.3)

    def count(key):
        for i in range(1, 2001):
            service.update_state(**{key: i})
    threads = [threading.Thread(target=count, args=(key,)) for key in "ab"]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wait_until(lambda: seen and seen[-1] == {"a": 2000, "b": 2000}, 5), seen[-3:]
    backwards = [(p, q) for p, q in zip(seen, seen[1:]) if q["a"] < p["a"] or q["b"] < p["b"]]
    assert backwards == []
    sub.undeclare()
    service.close()


def test_liveliness_and_no_such_service(sessions):
    client = Client(sessions(), PREFIX)
    with pytest.raises(NoSuchService):
        client.call("demo", "move", {"x": 1}, timeout=1)
    events = []
    watcher = sessions().liveliness().declare_subscriber(f"{PREFIX}/@alive/**", lambda s: events.append(str(s.kind)))
    service, _ = make_demo(sessions())
    assert wait_until(lambda: client.alive("demo"), 3)
    service.close()
    assert wait_until(lambda: not client.alive("demo"), 3)
    assert wait_until(lambda: len(events) >= 2, 3)
    assert "PUT" in events[0] and "DELETE" in events[1]
    with pytest.raises(RemoteError) as err:
        make_demo(sessions())
        wait_until(lambda: client.alive("demo"), 3)
        client.call("demo", "fly", {})
    assert err.value.code == "unknown_command"
    watcher.undeclare()


def test_timeout_is_told_apart(sessions):
    service, _ = make_demo(sessions())
    client = Client(sessions(), PREFIX)
    assert wait_until(lambda: client.alive("demo"), 3)
    with pytest.raises(Timeout):
        client.call("demo", "slow", timeout=0.5)
    # a slow verb does not block the state queryable or other verbs
    assert client.call("demo", "move", {"x": 4}) == {"moved_to": 4.0, "speed": 50}
    service.close()


@pytest.fixture
def router_process():
    from conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(["poker-router", "--listen", endpoint], stdout=subprocess.PIPE, text=True)
    assert "listening" in proc.stdout.readline()
    yield endpoint
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=5) == 0  # Ctrl-C closes cleanly


def start_echo(endpoint):
    return subprocess.Popen(python_command(str(ROOT / "tests" / "echo_service.py"), "--mode", "client",
                                           "--connect", endpoint), cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def gone(client: Client) -> bool:
    """The killed echo service is told apart from a slow one: NoSuchService, not a timeout."""
    try:
        client.call("echo", "echo", {"text": "again"}, timeout=0.5)
    except NoSuchService:
        return True
    except Timeout:
        return False
    return False


def test_two_processes_through_router(router_process):
    from services.core.config import ZenohConfig, ZenohMode
    from services.core.zservice import open_session

    echo = start_echo(router_process)
    try:
        with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(router_process,))) as session:
            client = Client(session, "poker/t1")
            assert wait_until(lambda: client.alive("echo"), 10)
            assert client.call("echo", "echo", {"text": "hi"}) == {"echo": "hi"}
            echo.kill()
            echo.wait()
            assert wait_until(lambda: gone(client), 10, 0.05)
    finally:
        echo.kill()


def test_sigterm_stops_a_service_cleanly(router_process):
    echo = start_echo(router_process)
    time.sleep(1.5)
    echo.send_signal(signal.SIGTERM)
    assert echo.wait(timeout=5) == 0


def test_zenoh_cli_reads_state_and_never_runs_commands(router_process, tmp_path):
    from services.core.config import ZenohConfig, ZenohMode
    from services.core.zservice import open_session

    with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(router_process,))) as session:
        service = Service(session, "poker/t1", "demo")
        invoked = threading.Event()
        service.command("move", lambda: invoked.set() or {})
        service.update_state(phase="idle", cards=13)
        cli = ["zenoh", "--mode", "client", "--connect", router_process,
               "--cfg", "scouting/multicast/enabled:false", "--cfg", "queries_default_timeout:2000"]
        out = subprocess.run(cli + ["get", "-s", "poker/t1/**", "--decoder", "json"],
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        assert {"phase": "idle", "cards": 13} in [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
        assert not invoked.is_set()
        service.close()


def test_a_service_is_never_seen_without_its_state(sessions):
    """The initial state is in place before the liveliness token: whoever sees the service alive
    reads that state, never an empty one."""
    client = Client(sessions(), PREFIX)
    seen = []
    token_watch = client.session.liveliness().declare_subscriber(
        f"{PREFIX}/@alive/ready", lambda sample: seen.append(str(sample.kind)))
    time.sleep(0.2)
    service = Service(sessions(), PREFIX, "ready", {"phase": "idle"})
    assert wait_until(lambda: seen, 3)
    assert client.state("ready") == {"phase": "idle"}
    token_watch.undeclare()
    service.close()


def test_an_unknown_verb_gets_an_error_naming_the_verbs_there_are(sessions):
    """Not silence: the reply comes from the service itself, and a served verb answers once."""
    service, _ = make_demo(sessions())
    client = Client(sessions(), PREFIX)
    assert wait_until(lambda: client.alive("demo"), 3)
    replies = list(client.session.get(f"{PREFIX}/demo/@cmd/fly", payload=b"{}", timeout=3))
    assert len(replies) == 1 and replies[0].err is not None
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == "unknown_command" and "crash, move, slow" in body["message"] and "'fly'" in body["message"]
    assert len(list(client.session.get(f"{PREFIX}/demo/@cmd/move", payload=b'{"x": 1}', timeout=3))) == 1
    service.close()
