"""A whole simulated round (every service in this process, through Zenoh): wall time and robot
time per phase, the whole round's wall time, and one card transfer's robot time.

    python bench/bench_round.py [--seed 1] [--rounds 3] [--stream HZ]

``--stream HZ``: the camera streams its frames all the while (a round must not slow down for it).
"""
from __future__ import annotations

import argparse
import json
import socket
import tempfile
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

from services.conductor.robot import play_round, start_cell
from services.core.config import CellConfig


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--stream", type=float, default=0.0, help="camera frames per second during the round")
    args = parser.parse_args()
    for k in range(args.rounds):
        with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack, socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
            s.close()
            base = CellConfig()
            config = replace(base, conductor=replace(base.conductor, journal=f"{tmp}/j.sqlite", out_dir=f"{tmp}/run"),
                             detector=replace(base.detector, annotated_dir=f"{tmp}/det"))
            started = time.perf_counter()
            client = start_cell(config, endpoint, stack)
            client.call("camera", "stream", {"hz": args.stream})
            ready = time.perf_counter()
            state = play_round(client, args.seed + k)
            done = time.perf_counter()
            report = json.loads(Path(state["report"]).read_text())
            phases = "  ".join(f"{p} {t['wall_s']:.2f}/{t['robot_s']:.1f}" for p, t in report["timings"].items())
            transfer = (report["timings"]["get_cards"]["robot_s"] + report["timings"]["play"]["robot_s"]) / 26
            print(f"round {k + 1} (seed {args.seed + k}): start-up {ready - started:.1f} s, round {done - ready:.1f} s "
                  f"wall; per phase wall/robot s: {phases}; one card transfer {transfer:.2f} s robot; "
                  f"every card placed: {report['every_card_placed']}")


if __name__ == "__main__":
    main()
