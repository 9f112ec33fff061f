"""Hosts of their own for tests, and the secured cell on them.

The hosts are Linux network namespaces joined by veth pairs to a bridge in the router's
namespace, addresses inside the namespaces only (nothing on this machine's own interfaces
changes). Each host's link is one veth pair, so a test can pull its cable (``Hosts.cut``) and plug
it back (``Hosts.restore``). ``SecureCell`` puts the router on one host, the arm with its twin on a
second and the other services on a third, over TLS with mutual authentication and the router's
access control; ``Console`` is a person's session on a host, driven from the test line by line
(``python -m tests.netns CONFIG`` is its other end). Everything is removed afterwards, whatever
happened; every process started on a host is ended with its whole process group; every wait
has a time limit.
"""
from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parent.parent
# the router, the arm with its twin, the other services, and a fourth host (a stranger's, or a person's console)
HOSTS = {"r": "10.99.0.1", "a": "10.99.0.2", "s": "10.99.0.3", "x": "10.99.0.4"}
SERVICE_HOST = {"arm": "a", "camera": "s", "detector": "s", "strategy": "s", "conductor": "s"}
PORT = 7447
ROUTER = f"tls/{HOSTS['r']}:{PORT}"
LIMIT_S = 90  # one command run on a host, one answer of a console
_made = itertools.count()  # several sets of hosts in one test run never share a name


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=20)


class Hosts:
    """The namespaces of one test: ``hosts[h]`` is host ``h``'s namespace; the processes started
    on them are ended by ``close`` (``network_hosts`` does it)."""

    def __init__(self, tag: str):
        self.tag = tag
        self.names = {h: f"{tag}{h}" for h in HOSTS}
        self.procs: list[subprocess.Popen] = []

    def __getitem__(self, host: str) -> str:
        return self.names[host]

    def outer(self, host: str) -> str:
        """The bridge's end of ``host``'s cable."""
        return f"{self.tag}{host}o"

    def cut(self, host: str) -> None:
        """Pull ``host``'s cable at the bridge: its packets go nowhere, its address stays."""
        sh("ip", "-n", self.names["r"], "link", "set", self.outer(host), "down")

    def restore(self, host: str) -> None:
        sh("ip", "-n", self.names["r"], "link", "set", self.outer(host), "up")

    def start(self, host: str, *args: str, log: Path, stdin: int | None = None) -> subprocess.Popen:
        """``python ARGS`` on ``host`` in a process group of its own, its output written to ``log``."""
        with open(log, "ab") as out:
            proc = subprocess.Popen(["ip", "netns", "exec", self.names[host], sys.executable, *args], cwd=ROOT,
                                    start_new_session=True, stdin=stdin, stdout=out, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def run(self, host: str, *args: str, timeout: float = LIMIT_S) -> subprocess.CompletedProcess:
        """A command on ``host`` to its end, within ``timeout``."""
        return subprocess.run(["ip", "netns", "exec", self.names[host], *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=timeout)

    def python(self, host: str, script: str, timeout: float = LIMIT_S) -> dict:
        """A Python script on ``host``; its last line of output, read as JSON."""
        done = self.run(host, sys.executable, "-c", script, timeout=timeout)
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    @staticmethod
    def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
        """End ``proc`` and everything it started (its process group)."""
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)

    def close(self) -> None:
        for proc in reversed(self.procs):
            self.stop(proc)
        for name in self.names.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)


@contextmanager
def network_hosts() -> Iterator[Hosts]:
    """Four hosts on a bridge in the router's namespace; removed afterwards, whatever happened."""
    hosts = Hosts(f"pk{os.getpid() % 100000}{next(_made) % 100}")
    try:
        for name in hosts.names.values():
            sh("ip", "netns", "add", name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        router = hosts["r"]
        sh("ip", "-n", router, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", router, "addr", "add", f"{HOSTS['r']}/24", "dev", "br0")
        sh("ip", "-n", router, "link", "set", "br0", "up")
        for h in ("a", "s", "x"):
            inner, outer = f"{hosts.tag}{h}i", hosts.outer(h)
            sh("ip", "link", "add", inner, "type", "veth", "peer", "name", outer)
            sh("ip", "link", "set", inner, "netns", hosts[h])
            sh("ip", "link", "set", outer, "netns", router)
            sh("ip", "-n", router, "link", "set", outer, "master", "br0", "up")
            sh("ip", "-n", hosts[h], "addr", "add", f"{HOSTS[h]}/24", "dev", inner)
            sh("ip", "-n", hosts[h], "link", "set", inner, "up")
        yield hosts
    finally:
        hosts.close()


class SecureCell:
    """The cell on ``hosts``: the identities of ``poker-certs``, the router with its access
    control on host r, the arm with its twin on host a, the other services on host s. ``lease_s``
    is every link's lease; ``extra`` adds TOML to the config of the service it names."""

    def __init__(self, hosts: Hosts, tmp: Path, lease_s: float | None = None, extra: dict[str, str] | None = None):
        from services.core.certs import init, write_acl

        self.hosts, self.tmp, self.lease_s = hosts, tmp, lease_s
        self.certs = tmp / "certs"
        init(self.certs, (HOSTS["r"],))
        acl = write_acl(self.certs)
        self.journal = tmp / "journal.sqlite"  # the arm's op record and the twin's world lie beside it
        self.router_config = self.config("router", f'[router]\nlisten = ["{ROUTER}"]\nacl = "{acl}"\n')
        self.router = self.start_router()
        for service, host in SERVICE_HOST.items():
            config = self.config(service, (extra or {}).get(service, ""))
            hosts.start(host, "-m", f"services.{service}.cli", "--config", str(config), log=tmp / f"{service}.log")

    def config(self, name: str, extra: str = "") -> Path:
        """The cell config of identity ``name``: a Zenoh client of the router over TLS with its pair."""
        lease = f"lease_s = {self.lease_s}\n" if self.lease_s else ""
        text = (f'[zenoh]\nmode = "client"\nconnect = ["{ROUTER}"]\n{lease}'
                f'[zenoh.tls]\nca = "{self.certs / "ca.pem"}"\ncertificate = "{self.certs / f"{name}.pem"}"\n'
                f'key = "{self.certs / f"{name}.key"}"\n'
                f'[conductor]\njournal = "{self.journal}"\nout_dir = "{self.tmp / "round"}"\n'
                f'[detector]\nannotated_dir = "{self.tmp / "det"}"\n' + extra)
        path = self.tmp / f"{name}.toml"
        path.write_text(text)
        return path

    def start_router(self) -> subprocess.Popen:
        """The router on host r, once it listens."""
        log = self.tmp / "router.log"
        seen = log.read_text() if log.exists() else ""
        proc = self.hosts.start("r", "-m", "services.core.router", "--config", str(self.router_config), log=log)
        deadline = time.monotonic() + LIMIT_S
        while log.read_text().count("poker-router listening") <= seen.count("poker-router listening"):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.05)
        return proc

    def kill_router(self) -> None:
        self.hosts.stop(self.router, signal.SIGKILL)

    def console(self, host: str, identity: str) -> Console:
        proc = self.hosts.start(host, "-m", "tests.netns", str(self.config(identity)), stdin=subprocess.PIPE,
                                log=self.tmp / f"console-{identity}.log")
        return Console(proc, self.tmp / f"console-{identity}.log")


class Console:
    """A person's Zenoh session on a host, asked one JSON line at a time, answered one JSON line
    at a time in the console's log (``call``, ``state``, ``verbs``, ``alive``, ``wait``)."""

    def __init__(self, proc: subprocess.Popen, log: Path):
        self.proc, self.log, self._read = proc, log, 0

    def ask(self, timeout: float = LIMIT_S, **request) -> dict:
        self.proc.stdin.write((json.dumps(request) + "\n").encode())
        self.proc.stdin.flush()
        deadline = time.monotonic() + timeout
        while True:
            for line in self.log.read_bytes()[self._read:].splitlines(keepends=True):
                if not line.endswith(b"\n"):
                    break  # still being written
                self._read += len(line)
                if line.startswith(b"{"):
                    answer = json.loads(line)
                    if "error" in answer:
                        raise AssertionError(f"{request}: {answer}")
                    return answer["ok"]
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log.read_text()[-3000:]
            time.sleep(0.02)

    def call(self, service: str, verb: str, request: dict | None = None, timeout: float = 10) -> dict:
        return self.ask(do="call", service=service, verb=verb, request=request, call_timeout=timeout)

    def state(self, service: str) -> dict:
        return self.ask(do="state", service=service)

    def verbs(self, service: str) -> list[str]:
        """The verbs of ``service``, as its answer to a verb it lacks names them."""
        return self.ask(do="verbs", service=service)

    def alive(self, *services: str, within: float = 60) -> bool:
        return self.ask(do="alive", services=services, within=within, timeout=within + LIMIT_S)

    def wait(self, service: str, within: float, match: dict | None = None, prefix: dict | None = None,
             has: tuple[str, ...] = (), ends: dict | None = None) -> dict:
        """``service``'s state once its values equal ``match``, start with ``prefix`` and it has the
        keys ``has``; or once a value is one of ``ends[key]`` (the wait is over: it never matches
        now); or after ``within`` seconds. Returns ``{"state", "matched"}``."""
        return self.ask(do="wait", service=service, within=within, match=match or {}, prefix=prefix or {},
                        has=list(has), ends=ends or {}, timeout=within + LIMIT_S)


def _serve(client, ask: dict):
    from services.core.errors import PokerError, RemoteError
    from services.core.zservice import wait_until

    if ask["do"] == "call":
        return client.call(ask["service"], ask["verb"], ask["request"], timeout=ask["call_timeout"])
    if ask["do"] == "state":
        return client.state(ask["service"])
    if ask["do"] == "verbs":
        try:
            client.call(ask["service"], "no-such-verb")
        except RemoteError as exc:
            if exc.code == "unknown_command":
                return [v.strip(" .") for v in exc.message.rsplit(":", 1)[1].split(",")]
            raise
        raise PokerError(f"{ask['service']} answered a verb it lacks")
    if ask["do"] == "alive":
        return wait_until(lambda: all(client.alive(s) for s in ask["services"]), ask["within"], 0.2)
    seen = {"state": None, "matched": False}

    def look() -> bool:
        try:
            state = client.state(ask["service"])
        except PokerError:
            return False  # away for now (its link, or the router, is down): look again
        seen["state"] = state
        seen["matched"] = (all(state.get(k) == v for k, v in ask["match"].items())
                           and all(str(state.get(k)).startswith(v) for k, v in ask["prefix"].items())
                           and all(k in state for k in ask["has"]))
        return seen["matched"] or any(state.get(k) in v for k, v in ask["ends"].items())

    wait_until(look, ask["within"], 0.02)
    return seen


def main(config_path: str) -> None:
    """The console's end on its host: one JSON request a line on stdin, one JSON answer a line."""
    from services.core.config import load_config
    from services.core.errors import PokerError
    from services.core.zservice import Client, open_session

    config = load_config(config_path)
    with open_session(config.zenoh) as session:
        client = Client(session, config.prefix)
        for line in sys.stdin:
            try:
                answer = {"ok": _serve(client, json.loads(line))}
            except PokerError as exc:
                answer = {"error": exc.code, "message": exc.message}
            print(json.dumps(answer), flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
