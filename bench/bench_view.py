"""The operator's page: how soon a phase change is drawn on the page after the conductor
publishes it, and whether the page keeps up while the camera streams at 10 fps.

poker-router, poker-view and poker-camera (folder backend, a 1280x960 twin photo) run as their
own OS processes; this process stands in for the conductor, publishing its state and phase event
through the same ``Service.update_state`` / ``Service.event`` calls and with the same event body
(``time`` taken just before the put), and drives headless Chromium (Playwright) on the page. The
page notes when it drew each phase change (after its animation frame); both clocks are this
machine's. The same changes are sent twice: with the camera quiet, then streaming at 10 fps.
While it streams, the page also reports how many frames it drew and how late a 50 ms timer of
its main thread fired (what a click would wait for).

    python bench/bench_view.py [--changes 200] [--interval 0.05] [--fps 10]
"""
from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import cv2
import numpy as np

from services.core.config import CellConfig, ZenohConfig, ZenohMode
from services.core.zservice import Client, Service, open_session, wait_until

SEQUENCE = ("dealing", "getting", "photo", "detecting", "arranging", "playing", "done")
LAG_PROBE = """() => { window.__lag = []; let last = performance.now();
  setInterval(() => { const now = performance.now(); window.__lag.push(now - last - 50); last = now; }, 50); }"""


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def twin_photo(folder: Path) -> None:
    from sim.twin import Twin

    twin = Twin(CellConfig())
    try:
        cards = twin.deal(seed=1)
        twin.fill_rack(cards)
        cv2.imwrite(str(folder / "rack.jpg"), twin.render())
    finally:
        twin.close()


def write_config(folder: Path, endpoint: str, view_port: int) -> Path:
    (folder / "frames").mkdir()
    twin_photo(folder / "frames")
    path = folder / "cell.toml"
    path.write_text(f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
                    f'[camera]\nbackend = "files"\nfolder = "{folder / "frames"}"\n'
                    f'[conductor]\njournal = "{folder / "journal.sqlite"}"\n[view]\nport = {view_port}\n')
    return path


def spawn(stack: ExitStack, args: list[str], ready_line: bool = False) -> None:
    """Start ``args``; with ``ready_line``, wait for its first line of output (the router's)."""
    proc = subprocess.Popen(args, stdout=subprocess.PIPE if ready_line else subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, text=True)
    if ready_line:
        proc.stdout.readline()

    def stop():
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    stack.callback(stop)


def publish_changes(conductor: Service, page, changes: int, interval: float, first_round: int) -> np.ndarray:
    """``changes`` phase changes as the conductor makes them; their latencies to the page, in ms."""
    seen_before = page.evaluate("window.__view.phaseLog.length")
    for k in range(changes):
        round_id, phase = first_round + k // len(SEQUENCE), SEQUENCE[k % len(SEQUENCE)]
        state = {"phase": phase, "round": round_id, "step": None, "hold": None}
        conductor.update_state(**state)
        conductor.event("phase", {"phase": phase, "round": round_id, "step": None, "reason": None, "time": time.time()})
        time.sleep(interval)
    page.wait_for_function(f"window.__view.phaseLog.length >= {seen_before + changes}", timeout=30_000)
    log = page.evaluate(f"window.__view.phaseLog.slice({seen_before})")
    return np.array([(e["seen"] - e["sent"]) * 1e3 for e in log])


def figures(name: str, ms: np.ndarray) -> None:
    p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
    print(f"{name:<34} n {len(ms)}  p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  max {ms.max():6.1f} ms")


def main() -> None:
    from playwright.sync_api import sync_playwright

    parser = argparse.ArgumentParser()
    parser.add_argument("--changes", type=int, default=200)
    parser.add_argument("--interval", type=float, default=0.05, help="seconds between phase changes")
    parser.add_argument("--fps", type=float, default=10.0)
    args = parser.parse_args()
    endpoint, view_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        config = write_config(Path(tmp), endpoint, view_port)
        spawn(stack, ["poker-router", "--listen", endpoint], ready_line=True)
        session = stack.enter_context(open_session(ZenohConfig(mode=ZenohMode.CLIENT, connect=(endpoint,))))
        for name in ("camera", "view"):
            spawn(stack, [f"poker-{name}", "--config", str(config)])
        client = Client(session, "poker/t1")
        if not wait_until(lambda: client.alive("camera") and client.alive("view"), 60, 0.2):
            sys.exit("poker-camera or poker-view did not start")
        conductor = Service(session, "poker/t1", "conductor", {"phase": "idle", "round": None})
        stack.callback(conductor.close)
        playwright = stack.enter_context(sync_playwright())
        browser = playwright.chromium.launch(executable_path=shutil.which("chromium"))
        stack.callback(browser.close)
        page = browser.new_page(viewport={"width": 1400, "height": 1200})
        page.goto(f"http://127.0.0.1:{view_port}/")
        page.wait_for_selector('#link[data-link="live"]')
        page.evaluate(LAG_PROBE)
        quiet = publish_changes(conductor, page, args.changes, args.interval, 1)
        client.call("camera", "stream", {"hz": args.fps})
        page.wait_for_function("window.__view.shown.camera > 0", timeout=30_000)
        page.evaluate("window.__lag = []")
        counts = "[window.__view.shown.camera, window.__view.received('camera')]"
        (shown0, got0), t0 = page.evaluate(counts), time.monotonic()
        streaming = publish_changes(conductor, page, args.changes, args.interval, 1000)
        (shown1, got1), seconds = page.evaluate(counts), time.monotonic() - t0
        lag = np.array(page.evaluate("window.__lag"))
        client.call("camera", "stream", {"hz": 0})
    print(f"phase change: conductor's put -> drawn on the page ({args.changes} changes, one every "
          f"{args.interval * 1e3:.0f} ms; poker-view its own process; headless Chromium)")
    figures("camera quiet", quiet)
    figures(f"camera streaming at {args.fps:g} fps", streaming)
    print(f"while streaming: camera frames announced to the page {(got1 - got0) / seconds:.1f} per s, drawn "
          f"{(shown1 - shown0) / seconds:.1f} per s; "
          f"main-thread timer late by p50 {np.percentile(lag, 50):.1f} ms, p99 {np.percentile(lag, 99):.1f} ms, "
          f"max {lag.max():.1f} ms")


if __name__ == "__main__":
    main()
