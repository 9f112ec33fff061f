"""A cell no stranger can drive: the router, the arm with its twin, and the other services on three
hosts of their own (Linux network namespaces joined by veth pairs to a bridge on the router's host,
addresses inside the namespaces only: tests/netns.py), TLS with mutual authentication, the router's
default-deny access control from ``poker-certs``, a reader with the zenoh CLI and a stranger on a
fourth host. The faults between these hosts are tests/test_network_faults.py."""
from __future__ import annotations

import json
import shutil

import pytest

from services.core.certs import access_control, add_identity, init, write_acl
from tests.conftest import ROOT
from tests.netns import HOSTS, PORT, ROUTER, SERVICE_HOST, SecureCell, network_hosts

MOVE = {"pose": [100.0, 610.0, 270.0, 125.0, 0.0, 45.0]}  # 20 mm above the photo pose: a move the arm makes


@pytest.fixture
def hosts():
    with network_hosts() as made:
        yield made


def zenoh_cli(cell: SecureCell, identity: str, *command: str) -> list[str]:
    """The zenoh CLI (zenoh-cli) on the stranger's host with ``identity``'s pair, as docs/security.md
    gives it; the lines it printed. Its errors go to stderr with exit code 0, so any is a failure."""
    tls = "transport/link/tls"
    done = cell.hosts.run("x", shutil.which("zenoh"), "--mode", "client", "--connect", ROUTER,
                          "--cfg", "scouting/multicast/enabled:false", "--cfg", "queries_default_timeout:3000",
                          "--cfg", f"{tls}/root_ca_certificate:{cell.certs / 'ca.pem'}",
                          "--cfg", f"{tls}/connect_certificate:{cell.certs / f'{identity}.pem'}",
                          "--cfg", f"{tls}/connect_private_key:{cell.certs / f'{identity}.key'}",
                          "--cfg", f"{tls}/enable_mtls:true", *command)
    assert done.returncode == 0 and "rror" not in done.stderr, (done.stdout, done.stderr[-2000:])
    return done.stdout.splitlines()


def test_roles_give_each_identity_only_what_it_needs(tmp_path):
    init(tmp_path)
    rules = access_control(json.loads((tmp_path / "roles.json").read_text()), "poker/t1")
    assert rules["default_permission"] == "deny"
    by_id = {r["id"]: r for r in rules["rules"]}
    assert "poker/t1/*/@cmd/*" in by_id["conductor:call-conductor"]["key_exprs"]
    assert by_id["view:call-view"]["key_exprs"] == ["poker/t1/conductor/@cmd/*"]
    assert not any(r["id"].startswith("reader:") and "query" in r["messages"] and any("@cmd" in k for k in r["key_exprs"])
                   for r in rules["rules"])
    assert oct((tmp_path / "reader.key").stat().st_mode & 0o777) == "0o600"
    add_identity(tmp_path, "tablet", "reader")
    subjects = json.loads(write_acl(tmp_path).read_text())["subjects"]
    assert {"id": "tablet", "cert_common_names": ["tablet"]} in subjects


@pytest.mark.timeout(300)
def test_a_round_across_hosts_and_a_stranger_who_cannot_steer(hosts, tmp_path):
    cell = SecureCell(hosts, tmp_path)
    operator = cell.console("s", "operator")
    assert operator.alive(*SERVICE_HOST)
    operator.call("conductor", "start", {"seed": 7})
    end = operator.wait("conductor", 150, match={"phase": "done"}, has=("report",), ends={"phase": ["failed", "aborted"]})
    assert end["matched"], end["state"]

    # the reader reads every service's state with the zenoh CLI ...
    states = dict(line.split(" ", 1) for line in zenoh_cli(cell, "reader", "get", "-s", "poker/t1/*/state",
                                                            "--decoder", "text", "--line", "{key} {value}"))
    assert set(states) == {f"poker/t1/{s}/state" for s in (*SERVICE_HOST, "sim")}
    assert json.loads(states["poker/t1/conductor/state"])["phase"] == "done"
    world = tmp_path / "journal.sqlite.twin.json"  # the twin's world, kept by the arm's host
    joints = json.loads(world.read_text())["joints"]
    # ... but its move, and every other command of every service, gets no reply, and nothing moves
    assert zenoh_cli(cell, "reader", "get", "-s", "poker/t1/arm/@cmd/move", "-v", json.dumps(MOVE),
                     "--encoder", "text", "--decoder", "text") == []
    verbs = {service: operator.verbs(service) for service in (*SERVICE_HOST, "sim")}
    assert "move" in verbs["arm"] and "start" in verbs["conductor"] and "deal" in verbs["sim"], verbs
    seen = cell.hosts.python("x", f"""
import json, time
from services.core.config import load_config
from services.core.zservice import open_session
config = load_config({str(cell.config("reader"))!r})
with open_session(config.zenoh) as s, open_session(config.zenoh) as impostor:
    def keys(selector, payload=None):
        return [str(r.ok.key_expr if r.ok is not None else r.err) for r in s.get(selector, payload=payload, timeout=3)]
    fake = impostor.declare_queryable("poker/t1/arm/state", lambda q: q.reply(q.key_expr, b'{{"fake": 1}}'))
    time.sleep(0.5)
    arm_states = [r.ok.payload.to_bytes().decode() for r in s.get("poker/t1/arm/state", timeout=3) if r.ok]
    answered = {{f"{{service}}/{{verb}}": keys(f"poker/t1/{{service}}/@cmd/{{verb}}", b"{{}}")
                for service, names in {verbs!r}.items() for verb in names}}
    print(json.dumps({{"answered": {{k: v for k, v in answered.items() if v}}, "any_cmd": keys("poker/t1/*/@cmd/*"),
                      "everything": keys("poker/**"), "fake_answered": any("fake" in a for a in arm_states)}}))
""")
    assert seen == {"answered": {}, "any_cmd": [], "everything": [], "fake_answered": False}
    assert json.loads(world.read_text())["joints"] == joints  # the twin: the arm has not moved
    operator.call("arm", "move", MOVE, timeout=30)  # the same request from one who may steer does move it
    assert json.loads(world.read_text())["joints"] != joints

    other = tmp_path / "other-ca"
    init(other)  # a stranger's own authority, with an "operator" of its own
    stranger = cell.hosts.python("x", f"""
import json
from services.core.config import TlsConfig, ZenohConfig, ZenohMode
from services.core.zservice import open_session
def attempt(endpoint, tls=None):
    try:
        with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,), tls=tls)) as s:
            return [str(r.ok.key_expr) for r in s.get("poker/t1/arm/state", timeout=3) if r.ok is not None]
    except Exception as exc:
        return "refused: " + str(exc)[:80]
forged = TlsConfig("{other / 'ca.pem'}", "{other / 'operator.pem'}", "{other / 'operator.key'}")
print(json.dumps({{"plain": attempt("tcp/{HOSTS['r']}:{PORT}"), "no_certificate": attempt("{ROUTER}"),
                  "other_ca": attempt("{ROUTER}", forged)}}))
""")
    assert all(str(v).startswith("refused") for v in stranger.values()), stranger


def test_the_shipped_secure_config_loads_with_real_identities(tmp_path):
    from services.core.config import load_config
    from services.core.zservice import zenoh_config

    init(tmp_path / "certs", ("192.168.1.10",))
    write_acl(tmp_path / "certs")
    text = (ROOT / "configs" / "secure.toml").read_text().replace("/etc/poker-robot/certs", str(tmp_path / "certs"))
    (tmp_path / "secure.toml").write_text(text)
    config = load_config(tmp_path / "secure.toml")
    assert config.zenoh.tls.certificate.endswith("arm.pem") and config.router.acl.endswith("acl.json5")
    assert config.zenoh.lease_s < 5  # a cable pulled for 5 s is noticed: the round holds, saying why
    zenoh_config(config.zenoh)  # Zenoh accepts the TLS settings
