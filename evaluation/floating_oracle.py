"""The 101 SayCan tasks' gold plans on the floating G1, in the robot layer: what the standing QP and the walking
policy can do, without the server or the gate (``ctm-mcp-eval --base floating`` runs them through MCP).

    python -m ctm_mcp.evaluation.floating_oracle [--tasks 1,2,5 | --tasks all] [--seed 0] [--out report.json]

Each task's gold plan runs call by call on a :class:`~ctm_mcp.robot.floating_kitchen.FloatingKitchenRobot` built
from the task's scene, every call whatever the earlier ones returned (as the MCP oracle does), each bound, checked
and run as the server runs it (``move_to`` walks to the location's stand-off pose, a held object at the carry
posture; ``grasp`` and ``place`` are :mod:`~ctm_mcp.robot.humanoid_manipulation`'s, a place into the trash can lets
go over it). The goal check is the task's own, over the same world view the MCP episode builds (where each object
rests, what each hand holds, where the robot stands, the locations it has stood at). No gate: this is the oracle
with the gate off.
Prints one line per task and the task success rate with a 95 % interval over tasks.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ctm_mcp.robot.exceptions import RobotError
from ctm_mcp.robot.floating_kitchen import FloatingKitchenRobot
from ctm_mcp.robot.humanoid import FloatingRobot
from ctm_mcp.robot.motion import location_of_base
from ctm_mcp.robot.skills.common import object_location

from .goals import ObjectView, WorldView
from .tasks import EvalTask, get_task, load_eval_tasks


@dataclass
class CallRecord:
    tool: str
    arguments: dict
    success: bool
    message: str
    sim_s: float


@dataclass
class FloatingEpisode:
    task_id: int
    instruction: str
    success: bool
    calls: list[CallRecord] = field(default_factory=list)
    visited: list[str] = field(default_factory=list)
    sim_s: float = 0.0
    wall_s: float = 0.0


def world_view(robot: FloatingRobot, visited: list[str]) -> WorldView:
    held = {o: h for h, o in robot.held.items() if o is not None}
    objects = tuple(ObjectView(name, start.kind.name, object_location(robot, name), held.get(name))
                    for name, start in robot.scene.objects.items())
    return WorldView(objects, location_of_base(robot), tuple(visited))


def run_task(task: EvalTask, seed: int = 0) -> FloatingEpisode:
    t0 = time.perf_counter()
    kitchen = FloatingKitchenRobot(task.scene, seed=seed)
    robot = kitchen.sim
    episode = FloatingEpisode(task.id, task.instruction, False)
    start = location_of_base(robot)
    if start is not None:
        episode.visited.append(start)
    for call in task.gold_plan:
        args = dict(call.arguments)
        s0 = robot.time_s
        try:
            outcome = kitchen.run(kitchen.bind(call.tool, args))
            ok, message = outcome.success, f"{outcome.reason.value}: {outcome.message}"
        except (RobotError, ValueError) as exc:      # an unknown target, or arguments the tool's model refuses
            ok, message = False, f"{type(exc).__name__}: {exc}"
        here = location_of_base(robot)
        if here is not None and (not episode.visited or episode.visited[-1] != here):
            episode.visited.append(here)
        episode.calls.append(CallRecord(call.tool, args, bool(ok), message, round(robot.time_s - s0, 2)))
    episode.success = bool(task.goal.holds(world_view(robot, episode.visited)))
    episode.sim_s = round(robot.time_s, 2)
    episode.wall_s = round(time.perf_counter() - t0, 2)
    return episode


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="all", help="'all' or comma-separated task ids")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write the episodes as JSON here")
    args = parser.parse_args(argv)
    tasks = load_eval_tasks() if args.tasks == "all" else [get_task(int(t)) for t in args.tasks.split(",")]
    episodes = []
    for task in tasks:
        ep = run_task(task, args.seed)
        episodes.append(ep)
        failed = [f"{c.tool}: {c.message}" for c in ep.calls if not c.success]
        print(f"task {ep.task_id:3d} {'ok  ' if ep.success else 'FAIL'} {ep.sim_s:6.1f} s sim {ep.wall_s:5.1f} s wall"
              + (f"  ({'; '.join(failed)})" if failed else ""), flush=True)
    k = sum(e.success for e in episodes)
    lo, hi = wilson(k, len(episodes))
    sim = sum(e.sim_s for e in episodes)
    wall = sum(e.wall_s for e in episodes)
    print(f"floating oracle, gate off: TSR {k / len(episodes):.3f} ({k}/{len(episodes)}, 95 % Wilson [{lo:.3f}, "
          f"{hi:.3f}]); {sim:.0f} s simulated in {wall:.0f} s wall ({sim / max(wall, 1e-9):.1f}x real time)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"tsr": k / len(episodes), "n": len(episodes), "interval95": [lo, hi],
                       "episodes": [asdict(e) for e in episodes]}, fh, indent=1, default=_jsonable)


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(type(value))


if __name__ == "__main__":
    main()
