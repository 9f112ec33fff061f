"""The twin's figures: wall time and robot time of 13 get-card and 13 play-card operations
(through the arm's controller, twin backend), and the render time of one photo.

    python bench/bench_twin.py [--seed 1]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from services.arm.backend import make_backend
from services.arm.controller import ArmController
from services.core.config import CellConfig


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    config = CellConfig()
    backend = make_backend(config)
    arm = ArmController(config, backend)
    backend.twin.deal(seed=args.seed)
    robot0, t0 = backend.read().robot_time_s, time.perf_counter()
    for slot in range(13):
        arm.get_card(slot)
    get_wall, get_robot = time.perf_counter() - t0, backend.read().robot_time_s - robot0
    arm.photo_pose()
    renders = []
    for _ in range(5):
        t = time.perf_counter()
        backend.twin.render()
        renders.append(time.perf_counter() - t)
    robot0, t0 = backend.read().robot_time_s, time.perf_counter()
    slot = 0
    for place, n in (("front", 3), ("middle", 5), ("back", 5)):
        for index in range(n):
            arm.play_card(slot, place, index)
            slot += 1
    play_wall, play_robot = time.perf_counter() - t0, backend.read().robot_time_s - robot0
    w, h = config.camera.intrinsics.width, config.camera.intrinsics.height
    print(f"13 get-card:  wall {get_wall:.2f} s, robot {get_robot:.1f} s ({get_robot / get_wall:.0f}x real time), "
          f"one transfer {get_robot / 13:.2f} s robot time")
    print(f"13 play-card: wall {play_wall:.2f} s, robot {play_robot:.1f} s ({play_robot / play_wall:.0f}x real time), "
          f"one transfer {play_robot / 13:.2f} s robot time")
    print(f"one photo {w}x{h} (render scale {config.sim.render_scale}): median {np.median(renders) * 1e3:.0f} ms "
          f"(TinyRenderer)")
    backend.close()


if __name__ == "__main__":
    main()
