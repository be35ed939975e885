"""The floating G1: real-time factor standing and walking, walking speed, and how far the CoM strays.

    python bench/bench_floating.py [--stand-s 10]

Standing: the whole-body contact QP holds the robot for ``--stand-s`` simulated seconds; prints the real-time
factor, the QP's and Pinocchio's mean time per step, and the smallest margin of the CoM inside the soles.
Walking: a tour that walks every ordered pair of the five locations once (20 walks, from the table), each
walk along the A* path under the ONNX policy, then standing on the QP; prints per walk the distance, the time, the
mean speed, the final position and heading errors and the smallest (most negative) margin of the CoM's ground
projection inside the support polygon of the feet in contact (a walking gait has the CoM outside it during single
support; the figure says how far), then the tour's real-time factor. Runs on one core (BLAS limited to one thread).
"""

from __future__ import annotations

import argparse
import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import time

import numpy as np
from ctm_mcp.robot.catalog import LOCATIONS
from ctm_mcp.robot.humanoid import FloatingRobot
from ctm_mcp.robot.kitchen import standoff_pose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stand-s", type=float, default=10.0)
    args = parser.parse_args()

    robot = FloatingRobot(at="table")
    robot.track_com_margin = True   # the figure below; a walk skips it unless asked (see WalkingMixin)
    robot.stand()
    b = robot.balance.timings
    steps0, qp0, pin0 = b.steps, b.qp_s, b.pinocchio_s
    margin = float("inf")
    t0 = time.perf_counter()
    for _ in range(int(args.stand_s * 10)):
        robot.settle(0.1)
        margin = min(margin, robot.balance.support_polygon_margin())
    wall = time.perf_counter() - t0
    n = b.steps - steps0
    print(f"standing {args.stand_s:.0f} s: {args.stand_s / wall:.1f}x real time; QP {1e3 * (b.qp_s - qp0) / n:.3f} ms, "
          f"Pinocchio {1e3 * (b.pinocchio_s - pin0) / n:.3f} ms per step; CoM at least {100 * margin:.1f} cm "
          f"inside the soles; {b.failures} QP failures")

    order = list(LOCATIONS)
    # Every ordered pair once: with five locations, the cycles 0 → k → 2k → ... → 0 (mod 5) for k = 1..4 each
    # start and end at the table and together hold all 20 walks.
    tour = [order[(k * i) % len(order)] for k in range(1, len(order)) for i in range(1, len(order) + 1)]
    sim_s = wall_s = 0.0
    speeds, errors, yaw_errors, margins = [], [], [], []
    here = "table"
    print(f"{'walk':<30} {'m':>5} {'s':>5} {'m/s':>5} {'err cm':>7} {'yaw rad':>7} {'CoM margin cm':>13}")
    for goal in tour:
        t = time.perf_counter()
        s0 = robot.time_s
        result = robot.walk_to(standoff_pose(LOCATIONS[goal]))
        wall_s += time.perf_counter() - t
        sim_s += robot.time_s - s0
        speed = result.distance_m / result.duration_s
        speeds.append(speed)
        errors.append(result.final_error_m)
        yaw_errors.append(result.final_yaw_error_rad)
        margins.append(result.min_com_margin_m)
        flag = "" if result.reached and not result.fell else ("  FELL" if result.fell else "  not reached")
        print(f"{here + ' -> ' + goal:<30} {result.distance_m:5.2f} {result.duration_s:5.1f} {speed:5.2f} "
              f"{100 * result.final_error_m:7.1f} {result.final_yaw_error_rad:7.3f} "
              f"{100 * result.min_com_margin_m:13.1f}{flag}")
        here = goal
    print(f"{len(speeds)} walks: mean speed {np.mean(speeds):.2f} m/s (walking and turning, stop included); final "
          f"error mean {100 * np.mean(errors):.1f} cm, worst {100 * max(errors):.1f} cm; heading error worst "
          f"{max(yaw_errors):.3f} rad; CoM outside the support polygon by at most {-100 * min(margins):.1f} cm; "
          f"{sim_s / wall_s:.1f}x real time")


if __name__ == "__main__":
    main()
