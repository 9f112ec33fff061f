"""Query round trip between two OS processes through poker-router: the helper's command call
against a raw Zenoh get on a raw queryable, measured in the same run.

    python bench/bench_zenoh.py [--n 2000]
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from services.core.config import ZenohConfig, ZenohMode
from services.core.zservice import Client, open_session, wait_until

ROOT = Path(__file__).resolve().parent.parent

SERVER = r"""
import sys, zenoh
from services.core.config import ZenohConfig, ZenohMode
from services.core.zservice import Service, open_session
from services.core.cli import wait_for_stop
with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(sys.argv[1],))) as s:
    service = Service(s, "poker/bench", "echo")
    service.command("echo", lambda: {"ok": True, "pad": "x" * 160})
    raw = s.declare_queryable("poker/bench/raw", lambda q: (q.reply(q.key_expr, b'{"ok":true}'), q.drop()))
    print("ready", flush=True)
    wait_for_stop()
    service.close()
"""


def percentiles(samples: list[float]) -> str:
    ms = np.array(samples) * 1e3
    return f"p50 {np.percentile(ms, 50):.3f} ms  p99 {np.percentile(ms, 99):.3f} ms"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=2000)
    n = parser.parse_args().n
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    router = subprocess.Popen(["poker-router", "--listen", endpoint], stdout=subprocess.PIPE, text=True)
    router.stdout.readline()
    server = subprocess.Popen([sys.executable, "-c", SERVER, endpoint], stdout=subprocess.PIPE, text=True, env=env)
    server.stdout.readline()
    try:
        with open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))) as session:
            client = Client(session, "poker/bench")
            wait_until(lambda: client.alive("echo"), 10)
            helper, raw = [], []
            for _ in range(200):  # warm up
                client.call("echo", "echo")
                list(session.get("poker/bench/raw", timeout=2))
            for _ in range(n):
                t0 = time.perf_counter()
                client.call("echo", "echo")
                helper.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                list(session.get("poker/bench/raw", timeout=2))
                raw.append(time.perf_counter() - t0)
        print(f"client -> poker-router -> service process, {n} queries each")
        print(f"  helper Client.call (JSON, validated, worker thread): {percentiles(helper)}")
        print(f"  raw zenoh get on a callback queryable:               {percentiles(raw)}")
    finally:
        server.terminate()
        server.wait()
        router.terminate()
        router.wait()


if __name__ == "__main__":
    main()
