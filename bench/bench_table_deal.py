"""Cards dealt anywhere (cell.deal = "table") on the twin: seeded table deals played as whole
rounds through the services, with the camera model measured first from ChArUco photos.

    python bench/bench_table_deal.py [--deals 20] [--seed 1] [--box 3]      # --deals 200: the issue's count

Prints: the calibration's residual at the deal area and the rack; the share of deals whose 13
cards were all racked with no person asked; the holds by name (a round that holds is aborted
there and counted as needing help); cards ever dropped outside the area or the rack; the pick
position error RMS (mm, cup to card centre) and yaw error RMS (deg); robot time per card got
from the table, against ``--box`` box deals played in the same run.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import socket
import tempfile
import time
from collections import Counter
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

from services.arm.calibration import calibrate_board_on_twin
from services.conductor.robot import SERVICES, start_cell
from services.core.config import CellConfig, DealKind
from services.core.poses import matrix_to_pose
from services.core.zservice import wait_until


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def calibrated(config: CellConfig) -> tuple[CellConfig, object]:
    result = calibrate_board_on_twin(config)
    b = result.board
    calibration = replace(config.calibration, camera_matrix=tuple(tuple(map(float, r)) for r in b.model.K),
                          distortion=tuple(map(float, b.model.dist)), hand_eye=tuple(map(float, matrix_to_pose(b.model.hand_eye))),
                          board_views=b.views, reprojection_px=b.reprojection_px,
                          residual_deal_mm=b.residual_deal_mm, residual_rack_mm=b.residual_rack_mm)
    return replace(config, calibration=calibration), result


def play(client, seed: int, timeout_s: float = 300.0) -> tuple[dict, str | None]:
    """One round; (the conductor's last state, the name of the hold that stopped it or None)."""
    rid = client.call("conductor", "start", {"seed": seed}, timeout=10)["round"]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = client.state("conductor")
        if state["round"] == rid and state["phase"] == "waiting_for_person":
            client.call("conductor", "abort", {})
            wait_until(lambda: client.state("conductor")["phase"] == "aborted", 30, 0.1)
            return state, (state.get("hold") or {}).get("name") or "unnamed"
        if state["round"] == rid and state["phase"] in ("aborted", "failed"):
            return state, state["phase"]
        if state["round"] == rid and state["phase"] == "done" and _report(state, rid) is not None:
            return state, None
        time.sleep(0.1)
    return client.state("conductor"), "timeout"


def _report(state: dict, rid: int) -> dict | None:
    """Round ``rid``'s report once it is written (the state still names the last one's meanwhile)."""
    try:
        report = json.loads(Path(state.get("report", "")).read_text())
    except (OSError, ValueError):
        return None
    return report if report["round"] == rid else None


def run(config: CellConfig, seeds: range, out: Path, picks: list | None = None) -> tuple[list, Counter, int, list]:
    """Rounds of ``seeds`` on one cell: (per-card get robot times, holds by name, cards seen off
    the table's area or the rack, reports); a held round's pictures are kept in ``out``/seed-N."""
    holds, off, times, reports = Counter(), set(), [], []
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        config = replace(config, conductor=replace(config.conductor, journal=f"{tmp}/j.sqlite", out_dir=f"{tmp}/run"),
                         detector=replace(config.detector, annotated_dir=f"{tmp}/det"))
        client = start_cell(config, free_endpoint(), stack)
        seen = set()

        def watch(sample):
            world = json.loads(sample.payload.to_bytes())
            seen.update((card, w.get("x"), w.get("y")) for card, w in world["cards"].items() if w["where"] == "table")
            if picks is not None and world.get("last_pick") and (not picks or picks[-1] != world["last_pick"]):
                picks.append(world["last_pick"])
        sub = client.session.declare_subscriber(f"{config.prefix}/sim/state", watch)
        stack.callback(sub.undeclare)
        assert wait_until(lambda: all(client.alive(s) for s in SERVICES), 60, 0.2)
        for seed in seeds:
            state, hold = play(client, seed)
            if hold:
                holds[hold] += 1
                kept = out / f"seed-{seed}"
                shutil.rmtree(kept, ignore_errors=True)
                shutil.copytree(f"{tmp}/run", kept)
                print(f"  seed {seed}: {hold}: {(state.get('hold') or {}).get('reason')} (pictures in {kept})", flush=True)
            else:
                report = _report(state, state["round"])
                reports.append(report)
                times.append(report["timings"]["get_cards"]["robot_s"] / 13)
            off |= seen
            seen.clear()
    return times, holds, len(off), reports


def rms(values) -> float:
    values = list(values)
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--deals", type=int, default=20, help="seeded table deals (the issue asks for 200)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--box", type=int, default=3, help="box deals for the robot-time comparison")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-table-deal"), help="pictures of held deals")
    args = parser.parse_args()
    base = CellConfig()
    started = time.perf_counter()
    config, result = calibrated(replace(base, cell=replace(base.cell, deal=DealKind.TABLE)))
    b = result.board
    print(f"calibration: {b.views} ChArUco photos, reprojection {b.reprojection_px:.3f} px; residual "
          f"{b.residual_deal_mm:.2f} mm RMS at the deal area, {b.residual_rack_mm:.2f} mm RMS at the rack "
          f"(the affine map at the rack: {result.affine_rack_mm:.2f} mm) [{time.perf_counter() - started:.0f} s]", flush=True)
    picks: list[dict] = []
    started = time.perf_counter()
    times, holds, off, reports = run(config, range(args.seed, args.seed + args.deals), args.out, picks)
    wall = time.perf_counter() - started
    racked = sum(1 for r in reports if not r.get("holds") and r["every_card_placed"])
    print(f"{args.deals} table deals ({wall:.0f} s wall): all 13 racked without help in {racked} "
          f"({100 * racked / args.deals:.1f} %); holds by name: {dict(holds) or 'none'}; cards ever off the "
          f"area and the rack: {off}")
    print(f"picks: {len(picks)}; position error RMS {rms(p['offset_mm'] for p in picks):.2f} mm "
          f"(max {max((p['offset_mm'] for p in picks), default=float('nan')):.2f}); yaw error RMS "
          f"{rms(p['yaw_error_deg'] for p in picks):.2f} deg (max "
          f"{max((abs(p['yaw_error_deg']) for p in picks), default=float('nan')):.2f})")
    box_times, _, _, box_reports = run(base, range(args.seed, args.seed + args.box), args.out)
    table_card, box_card = sum(times) / max(len(times), 1), sum(box_times) / max(len(box_times), 1)
    transfer = [(r["timings"]["get_cards"]["robot_s"] + r["timings"]["play"]["robot_s"]) / 26 for r in box_reports]
    print(f"robot time per card got: table {table_card:.2f} s, box {box_card:.2f} s ({table_card - box_card:+.2f} s); "
          f"the box deal's card transfer (get and play) {sum(transfer) / max(len(transfer), 1):.2f} s")


if __name__ == "__main__":
    main()
