"""What the secured cell costs: a whole round on the twin and a command's round trip through the
router, over TLS with mutual authentication and the router's access control, against plain TCP,
measured in the same run (every service on its own session, one process, loopback).

    python bench/bench_secure.py [--rounds 3] [--calls 500]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.core.certs import init, write_acl
from services.core.config import CellConfig, TlsConfig, ZenohConfig, ZenohMode
from services.core.zservice import Client, open_session, wait_until

SERVICES = ("arm", "camera", "detector", "strategy", "conductor")


def _tls(certs: Path | None, name: str) -> TlsConfig | None:
    return TlsConfig(str(certs / "ca.pem"), str(certs / f"{name}.pem"), str(certs / f"{name}.key")) if certs else None


def start(config: CellConfig, port: int, certs: Path | None, stack: ExitStack) -> Client:
    from services.arm.service import ArmService
    from services.camera.service import CameraService
    from services.conductor.service import ConductorService
    from services.detector.service import DetectorService
    from services.strategy.service import StrategyService

    endpoint = f"{'tls' if certs else 'tcp'}/127.0.0.1:{port}"
    sections = {"access_control": write_acl(certs).read_text()} if certs else None
    stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.ROUTER, listen=(endpoint,), tls=_tls(certs, "router")),
                                     sections))
    factories = {"arm": ArmService, "camera": CameraService, "detector": DetectorService,
                 "strategy": StrategyService, "conductor": ConductorService}
    for name in SERVICES:
        session = stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,),
                                                               tls=_tls(certs, name))))
        stack.callback(factories[name](session, config).close)
    session = stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,),
                                                           tls=_tls(certs, "operator"))))
    client = Client(session, config.prefix)
    if not wait_until(lambda: all(client.alive(s) for s in SERVICES), 30):
        raise RuntimeError("the services did not come up")
    return client


def measure(client: Client, rounds: int, calls: int) -> tuple[list[float], np.ndarray]:
    walls = []
    for seed in range(rounds):
        t = time.perf_counter()
        client.call("conductor", "start", {"seed": 100 + seed}, timeout=10)
        while client.state("conductor")["phase"] not in ("done", "failed", "aborted"):
            time.sleep(0.02)
        walls.append(time.perf_counter() - t)
    trips = []
    for _ in range(calls):
        t = time.perf_counter()
        client.call("arm", "grip", {"closed": False}, timeout=10)
        trips.append((time.perf_counter() - t) * 1e3)
    return walls, np.array(trips)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=500)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        init(tmp / "certs")
        for label, certs, port in (("plain TCP", None, 7471), ("TLS + mTLS + ACL", tmp / "certs", 7472)):
            config = CellConfig()
            config = replace(config, conductor=replace(config.conductor, journal=str(tmp / f"{port}.sqlite"),
                                                       out_dir=str(tmp / f"round-{port}")),
                             detector=replace(config.detector, annotated_dir=str(tmp / f"det-{port}")))
            with ExitStack() as stack:
                walls, trips = measure(start(config, port, certs, stack), args.rounds, args.calls)
            print(f"{label:>17}: round wall time {np.median(walls):.2f} s median of {len(walls)}; "
                  f"arm/@cmd/grip round trip p50 {np.percentile(trips, 50):.3f} ms, p99 {np.percentile(trips, 99):.3f} ms")


if __name__ == "__main__":
    main()
