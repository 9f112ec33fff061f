"""A cell no stranger can drive: the router, the arm with its twin, and the other services on three
hosts of their own (Linux network namespaces joined by veth pairs to a bridge on the router's host,
addresses inside the namespaces only), TLS with mutual authentication, the router's default-deny
access control from ``poker-certs``, and a stranger on a fourth host."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.core.certs import access_control, add_identity, init, write_acl
from tests.conftest import ROOT

PORT = 7447
HOSTS = {"r": "10.99.0.1", "a": "10.99.0.2", "s": "10.99.0.3", "x": "10.99.0.4"}  # router, arm, services, stranger
SERVICE_HOST = {"arm": "a", "camera": "s", "detector": "s", "strategy": "s", "conductor": "s"}
LIMIT_S = 90

def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=20)


@pytest.fixture
def hosts():
    """Four namespaces on a bridge in the router's; removed afterwards, whatever happened."""
    tag = f"pk{os.getpid() % 100000}"
    names = {h: f"{tag}{h}" for h in HOSTS}
    try:
        for name in names.values():
            sh("ip", "netns", "add", name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        router = names["r"]
        sh("ip", "-n", router, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", router, "addr", "add", f"{HOSTS['r']}/24", "dev", "br0")
        sh("ip", "-n", router, "link", "set", "br0", "up")
        for h in ("a", "s", "x"):
            inner, outer = f"{tag}{h}i", f"{tag}{h}o"
            sh("ip", "link", "add", inner, "type", "veth", "peer", "name", outer)
            sh("ip", "link", "set", inner, "netns", names[h])
            sh("ip", "link", "set", outer, "netns", router)
            sh("ip", "-n", router, "link", "set", outer, "master", "br0", "up")
            sh("ip", "-n", names[h], "addr", "add", f"{HOSTS[h]}/24", "dev", inner)
            sh("ip", "-n", names[h], "link", "set", inner, "up")
        yield names
    finally:
        for name in names.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)


def identity_config(tmp: Path, certs: Path, name: str, extra: str = "") -> Path:
    endpoint = f"tls/{HOSTS['r']}:{PORT}"
    text = (f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
            f'[zenoh.tls]\nca = "{certs / "ca.pem"}"\ncertificate = "{certs / f"{name}.pem"}"\nkey = "{certs / f"{name}.key"}"\n'
            f'[conductor]\njournal = "{tmp / "journal.sqlite"}"\nout_dir = "{tmp / "round"}"\n'
            f'[detector]\nannotated_dir = "{tmp / "det"}"\n' + extra)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def in_host(ns: str, *args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs)


def run_in_host(ns: str, script: str) -> dict:
    done = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=LIMIT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


CLIENT = """
import json, time
from services.core.config import load_config
from services.core.zservice import open_session
config = load_config({config!r})
"""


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


@pytest.mark.timeout(240)
def test_a_round_across_hosts_and_a_stranger_who_cannot_steer(hosts, tmp_path):
    certs = tmp_path / "certs"
    init(certs, (HOSTS["r"],))
    acl = write_acl(certs)
    router_cfg = identity_config(tmp_path, certs, "router", f'[router]\nlisten = ["tls/{HOSTS["r"]}:{PORT}"]\nacl = "{acl}"\n')
    procs = [in_host(hosts["r"], "-m", "services.core.router", "--config", str(router_cfg))]
    try:
        time.sleep(1.0)
        for service, host in SERVICE_HOST.items():
            module = f"services.{service}.cli" if service != "conductor" else "services.conductor.cli"
            procs.append(in_host(hosts[host], "-m", module, "--config", str(identity_config(tmp_path, certs, service))))
        operator = identity_config(tmp_path, certs, "operator")
        result = run_in_host(hosts["s"], CLIENT.format(config=str(operator)) + """
from services.core.zservice import Client, wait_until
with open_session(config.zenoh) as s:
    c = Client(s, config.prefix)
    assert wait_until(lambda: all(c.alive(n) for n in ("arm", "camera", "detector", "strategy", "conductor")), 60, 0.3)
    c.call("conductor", "start", {"seed": 7}, timeout=10)
    deadline = time.time() + 120
    while time.time() < deadline and c.state("conductor")["phase"] not in ("done", "failed", "aborted"):
        time.sleep(0.3)
    state = c.state("conductor")
    print(json.dumps({"phase": state["phase"], "error": state.get("last_error")}))
""")
        assert result["phase"] == "done", result
        reader = identity_config(tmp_path, certs, "reader")
        seen = run_in_host(hosts["x"], CLIENT.format(config=str(reader)) + """
with open_session(config.zenoh) as s, open_session(config.zenoh) as impostor:
    def keys(selector):
        return [str(r.ok.key_expr) for r in s.get(selector, timeout=3) if r.ok is not None]
    fake = impostor.declare_queryable("poker/t1/arm/state", lambda q: q.reply(q.key_expr, b'{"fake": 1}'))
    time.sleep(0.5)
    arm_states = [r.ok.payload.to_bytes().decode() for r in s.get("poker/t1/arm/state", timeout=3) if r.ok]
    print(json.dumps({"state": keys("poker/t1/conductor/state"), "move": keys("poker/t1/arm/@cmd/move"),
                      "any_cmd": keys("poker/t1/*/@cmd/*"), "everything": keys("poker/**"),
                      "fake_answered": any("fake" in a for a in arm_states)}))
""")
        assert seen["state"] == ["poker/t1/conductor/state"]
        assert seen["move"] == seen["any_cmd"] == seen["everything"] == [] and not seen["fake_answered"]
        other = tmp_path / "other-ca"
        init(other)  # a stranger's own authority, with an "operator" of its own
        stranger = run_in_host(hosts["x"], f"""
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
print(json.dumps({{"plain": attempt("tcp/{HOSTS['r']}:{PORT}"), "no_certificate": attempt("tls/{HOSTS['r']}:{PORT}"),
                  "other_ca": attempt("tls/{HOSTS['r']}:{PORT}", forged)}}))
""")
        assert all(str(v).startswith("refused") for v in stranger.values()), stranger
    finally:
        for proc in reversed(procs):
            try:
                os.killpg(proc.pid, 15)
            except ProcessLookupError:
                pass
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)


def test_the_shipped_secure_config_loads_with_real_identities(tmp_path):
    from services.core.config import load_config
    from services.core.zservice import zenoh_config

    init(tmp_path / "certs", ("192.168.1.10",))
    write_acl(tmp_path / "certs")
    text = (ROOT / "configs" / "secure.toml").read_text().replace("/etc/poker-robot/certs", str(tmp_path / "certs"))
    (tmp_path / "secure.toml").write_text(text)
    config = load_config(tmp_path / "secure.toml")
    assert config.zenoh.tls.certificate.endswith("arm.pem") and config.router.acl.endswith("acl.json5")
    zenoh_config(config.zenoh)  # Zenoh accepts the TLS settings
