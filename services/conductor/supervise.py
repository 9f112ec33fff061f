"""``poker-robot up``'s supervisor: the router and every service as its own OS process.

- Nothing starts when a port the cell binds is taken (the router's, the page's, the TM emulator's):
  another cell is probably running there, and joining it would share its journal.
- A child that dies is reported and started again (the round goes on from the conductor's
  journal); one that keeps dying stops the cell.
- The children live in their own process group, so a Ctrl-C reaches ``up`` alone, which stops
  them in order; SIGTERM to ``up`` does the same, and a child outlives no ``up``: the kernel
  sends it SIGTERM when ``up`` dies, even by ``kill -9``.
"""
from __future__ import annotations

import ctypes
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field

from services.core.config import ArmBackend, CameraBackend, CellConfig
from services.core.errors import PokerError

RESTARTS = 5  # a child dying this often within RESTART_WINDOW_S stops the cell
RESTART_WINDOW_S = 60.0
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _host_port(endpoint: str) -> tuple[str, int]:
    host, _, port = endpoint.partition("/")[2].split("?")[0].rpartition(":")
    return host.strip("[]"), int(port)


def check_free(ports: dict[str, tuple[str, int]]) -> None:
    """Raise, naming the port, when any of ``ports`` ({what: (host, port)}) cannot be bound."""
    for what, (host, port) in ports.items():
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            try:
                s.bind((host, port))
            except OSError as exc:
                raise PokerError(f"port {port} on {host} ({what}) is in use ({exc.strerror}): another cell is "
                                 f"probably running there; nothing was started. Stop it, or give this cell "
                                 f"other ports (--listen tcp/{host}:PORT, the config's view.port)") from None


def emulated(config: CellConfig) -> bool:
    """The Modbus backend pointed at the TM emulator that ``poker-sim`` serves."""
    modbus = config.arm.modbus
    return config.arm.backend is ArmBackend.MODBUS and (modbus.host, modbus.port) == tuple(config.sim.emulator_listen)


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    deaths: list[float] = field(default_factory=list)

    def start(self) -> None:
        self.proc = subprocess.Popen(self.argv, start_new_session=True, preexec_fn=_die_with_parent)
        print(f"started {self.argv[0]} (pid {self.proc.pid})", flush=True)


class Supervisor:
    def __init__(self, config: CellConfig, config_path: str | None, endpoint: str, services: tuple[str, ...]):
        self.config = config
        self.endpoint = endpoint
        common = ["--mode", "client", "--connect", endpoint] + (["--config", config_path] if config_path else [])
        self.router = Child("router", ["poker-router", "--listen", endpoint])
        self.services = [Child(name, [f"poker-{name}", *common]) for name in services]
        self.stopping = False

    @property
    def children(self) -> list[Child]:
        return [self.router, *self.services]

    def ports(self) -> dict[str, tuple[str, int]]:
        ports = {"the router": _host_port(self.endpoint)}
        names = {c.name for c in self.services}
        if "view" in names:
            ports["the page"] = (self.config.view.host, self.config.view.port)
        if "sim" in names and emulated(self.config):
            ports["the TM emulator"] = tuple(self.config.sim.emulator_listen)
        if "camera" in names and self.config.camera.backend is CameraBackend.TMVISION:
            ports["the camera's TMvision server"] = (self.config.camera.tmvision.host, self.config.camera.tmvision.port)
        return ports

    def start(self) -> None:
        check_free(self.ports())
        self._start_router()
        for child in self.services:
            child.start()

    def _start_router(self) -> None:
        self.router.start()
        host, port = _host_port(self.endpoint)
        if not _wait_listening(host, port, 20.0):
            raise PokerError(f"poker-router did not listen on {self.endpoint} within 20 s")

    def watch(self) -> None:
        """Start again every child that died (called often by the loop that waits)."""
        for child in self.children:
            code = child.proc.poll()
            if code is None or self.stopping:
                continue
            now = time.monotonic()
            child.deaths = [t for t in child.deaths if now - t < RESTART_WINDOW_S] + [now]
            if len(child.deaths) > RESTARTS:
                raise PokerError(f"{child.argv[0]} died {len(child.deaths)} times within {RESTART_WINDOW_S:.0f} s "
                                 f"(last exit code {code}); the cell is stopped")
            print(f"{child.argv[0]} (pid {child.proc.pid}) died with exit code {code}; starting it again", flush=True)
            if child is self.router:
                self._start_router()  # the services find it again by themselves
                print(f"poker-router listening again on {self.endpoint}", flush=True)
            else:
                child.start()

    def stop(self) -> None:
        self.stopping = True
        running = [c.proc for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None]
        for proc in running:
            proc.send_signal(signal.SIGINT)
        for proc in running:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _wait_listening(host: str, port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection((host, port), timeout=0.5).close()
            return True
        except OSError:
            time.sleep(0.05)
    return False
