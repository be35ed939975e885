"""Labelled examples for the gate, from the simulation: try each call in a forked copy and record what happened.

For each seeded scene the generator walks the robot through a session of calls. Before each call it reads the
sensors and encodes the call; then it takes a snapshot, runs the call for real, labels it with the outcome class
(``success``, ``infeasible``, ``unsafe``, ``fail``) and either keeps the resulting state (a successful step of a
plausible plan, so later calls see the robot holding things and standing elsewhere) or restores the snapshot.

The calls mix the steps of plausible plans with deliberately bad ones: objects out of reach (``at back``), objects
at another location, goals inside the furniture or outside the room, grasps with full hands, places with empty
ones, and near-limit loads (an object made several times heavier for one grasp).

The scenes run as Ray tasks (:mod:`ctm_mcp.cluster`): locally one per core, or across a cluster
(``--ray-address``). A scene is a function of (base seed, scene id) alone (:func:`scene_seed`), whichever worker
runs it and in whatever order, and the dataset lists the scenes by id, so the arrays are the same for any number of
workers. A worker that dies is rerun (up to ``MAX_RETRIES`` times); a scene that still fails fails the run.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctm_mcp.schemas.vocabulary import (
    HAND_AUTO,
    HAND_FILL_ORDER,
    HANDS,
    MOTION_TOOLS,
    TOOL_GRASP,
    TOOL_MOVE_TO,
    TOOL_PLACE,
)

from ..config import OUTCOMES

LOCATION_WEIGHTS = {"table": 0.35, "close counter": 0.25, "far counter": 0.25, "user": 0.15}
START_AT = ("user", "table", "close counter", "far counter")


@dataclass
class Example:
    rgbd: np.ndarray
    proprio: np.ndarray
    tactile: np.ndarray
    call: np.ndarray
    label: int
    scene_id: int
    tool: str
    reason: str


@dataclass
class SceneReport:
    scene_id: int
    spec: str
    examples: list[Example] = field(default_factory=list)
    wall_s: float = 0.0


def random_scene(rng: np.random.Generator) -> str:
    from ctm_mcp.robot.catalog import OBJECT_KINDS

    kinds = list(OBJECT_KINDS)
    n = int(rng.integers(1, 6))
    parts = [f"robot at {rng.choice(START_AT)}"]
    locs, weights = list(LOCATION_WEIGHTS), np.array(list(LOCATION_WEIGHTS.values()))
    loc = locs[int(rng.choice(len(locs), p=weights / weights.sum()))]
    for _ in range(n):
        kind = kinds[int(rng.integers(len(kinds)))]
        # Objects often share a surface, as in the SayCan start states (two-object plans pick both up there).
        if rng.random() > 0.5:
            loc = locs[int(rng.choice(len(locs), p=weights / weights.sum()))]
        region = " at back" if loc != "user" and rng.random() < 0.15 else ""
        parts.append(f"{kind} on {loc}{region}")
    return ", ".join(parts)


def propose_call(robot: Any, rng: np.random.Generator) -> tuple[str, dict[str, Any], bool]:
    """A call to try next (a motion tool's name and its arguments), and whether it is a step of a plausible plan."""
    from ctm_mcp.robot.catalog import LOCATIONS
    from ctm_mcp.robot.tools import motion_tool

    state = robot.scene_state()
    here = state.location
    holding = state.held
    free = [o for o in state.objects if o.held_by is None]
    names = [o.name for o in state.objects]
    locations = list(LOCATIONS)
    if rng.random() < 0.6:
        # A sensible next step, the kind a SayCan plan takes: go to an object's place, pick it up (with the free hand
        # while the other holds something: two-object plans), go where it belongs, put it down.
        local = [o.name for o in free if o.location == here]
        hands = state.holding
        free_hands = [h for h in HAND_FILL_ORDER if hands.get(h) is None]
        if holding and here is not None and local and free_hands and rng.random() < 0.4:
            return TOOL_GRASP, {"object": str(rng.choice(local)), "hand": free_hands[0]}, True
        if holding and (here is None or rng.random() < 0.35):
            return TOOL_MOVE_TO, {"target": str(rng.choice(locations))}, True
        if holding and here is not None:
            full = [h for h in HAND_FILL_ORDER if hands.get(h) is not None]
            hand = str(rng.choice(full)) if len(full) > 1 or rng.random() < 0.5 else HAND_AUTO
            return TOOL_PLACE, {"location": here, "hand": hand}, True
        if local and rng.random() < 0.7:
            return TOOL_GRASP, {"object": str(rng.choice(local)),
                                "hand": str(rng.choice([HAND_AUTO, HAND_AUTO, *HANDS]))}, True
        if free:
            target = rng.choice(free)
            if target.location and rng.random() < 0.6:
                return TOOL_MOVE_TO, {"target": target.location}, True
            return TOOL_MOVE_TO, {"target": target.name}, True
        return TOOL_MOVE_TO, {"target": str(rng.choice(locations))}, True
    # A deliberately random call: move_to twice as often as each of the others, its arguments drawn by the tool.
    tool = str(rng.choice([TOOL_MOVE_TO, *MOTION_TOOLS]))
    args = motion_tool(tool).random_arguments(rng, names, locations)
    if args is None:          # nothing to grasp: a random place instead
        tool, args = TOOL_PLACE, motion_tool(TOOL_PLACE).random_arguments(rng, names, locations)
    assert args is not None
    return tool, args, False


def scene_seed(base_seed: int, scene_id: int) -> int:
    """The seed of scene ``scene_id``'s world (object placement) under ``base_seed``: a function of the two ids
    alone. With base seed 0 it is the scene id, as it was before base seeds entered it."""
    return (int(base_seed) * 1_000_003 + int(scene_id)) % (2**31)


def generate_scene(scene_id: int, calls: int, base_seed: int) -> SceneReport:
    """One scene's session of labelled calls (deterministic in ``scene_id`` and ``base_seed``: its call draws come
    from ``default_rng([base_seed, scene_id])`` and its world from :func:`scene_seed`)."""
    from ctm_mcp.ctm.sensors import pack_rgbd
    from ctm_mcp.robot import KitchenRobot, RobotError

    started = time.perf_counter()
    rng = np.random.default_rng([base_seed, scene_id])
    spec = random_scene(rng)
    report = SceneReport(scene_id, spec)
    try:
        robot = KitchenRobot(spec, seed=scene_seed(base_seed, scene_id))
    except (RobotError, ValueError):
        report.wall_s = time.perf_counter() - started
        return report
    for _ in range(calls):
        tool, args, sensible = propose_call(robot, rng)
        try:
            call = robot.bind(tool, args)
            frame = robot.sense(call)
        except (RobotError, ValueError):
            continue                       # rejected by validation: the gate never sees it
        snap = robot.snapshot()
        lifted = call.lifted_object
        heavy = lifted is not None and rng.random() < 0.08
        body = robot.sim.model.body(lifted).id if heavy else None
        if body is not None:
            mass, inertia = robot.sim.model.body_mass[body], robot.sim.model.body_inertia[body].copy()
            factor = float(rng.uniform(4.0, 12.0))
            robot.sim.model.body_mass[body] = mass * factor
            robot.sim.model.body_inertia[body] = inertia * factor
        try:
            outcome = robot.run(call)
        except (RobotError, ValueError):
            robot.restore(snap)
            continue
        finally:
            if body is not None:
                robot.sim.model.body_mass[body] = mass
                robot.sim.model.body_inertia[body] = inertia
        report.examples.append(Example(
            rgbd=pack_rgbd(frame.rgb, frame.depth), proprio=frame.proprio, tactile=frame.tactile, call=frame.call,
            label=OUTCOMES.index(outcome.outcome_class), scene_id=scene_id, tool=tool, reason=outcome.reason.value,
        ))
        keep = outcome.success and not heavy and (sensible or rng.random() < 0.3)
        if not keep:
            robot.restore(snap)
        robot.clear_stop()
    report.wall_s = time.perf_counter() - started
    return report


def _scene_job(scene_id: int, calls: int, base_seed: int) -> SceneReport:
    """A Ray task: one scene, on one CPU (torch on one thread, so that one worker per core fills the cores)."""
    import torch

    torch.set_num_threads(1)
    return generate_scene(scene_id, calls, base_seed)


def generate_reports(n_scenes: int, calls_per_scene: int, seed: int, workers: int | None = None,
                     progress: bool = True, ray_address: str | None = None) -> tuple[list[SceneReport], int]:
    """Every scene's report, in scene-id order, from Ray tasks (at most ``workers`` at once; default one per CPU of
    the cluster), and how many ran at once. A scene whose worker died more than ``MAX_RETRIES`` times, or that
    raised, stops the run with a :class:`RuntimeError` naming it."""
    import ray
    from tqdm import tqdm

    from ctm_mcp.cluster import MAX_RETRIES, ray_session, runtime_env, worker_count

    jobs = [(scene_id, calls_per_scene, seed) for scene_id in range(n_scenes)]
    reports: list[SceneReport] = []
    with ray_session(ray_address):
        task = ray.remote(_scene_job).options(num_cpus=1, max_retries=MAX_RETRIES, runtime_env=runtime_env())
        limit = worker_count(workers, len(jobs))
        todo = list(reversed(jobs))
        pending: dict[Any, tuple[int, int, int]] = {}
        with tqdm(total=len(jobs), disable=not progress, desc="scenes", unit="scene") as bar:
            while todo or pending:
                while todo and len(pending) < limit:      # at most `limit` scenes in flight: --workers caps it
                    job = todo.pop()
                    pending[task.remote(*job)] = job
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(ref)
                try:
                    reports.append(ray.get(ref))
                except ray.exceptions.RayError as exc:
                    for other in pending:
                        ray.cancel(other, force=True)
                    raise RuntimeError(f"scene {job[0]} failed (a dead worker is rerun up to {MAX_RETRIES} times): "
                                       f"{type(exc).__name__}: {exc}") from exc
                bar.update(1)
    reports.sort(key=lambda r: r.scene_id)
    return reports, limit


def generate(n_scenes: int, calls_per_scene: int, seed: int, workers: int | None, out: Path,
             progress: bool = True, ray_address: str | None = None) -> dict[str, Any]:
    """Generate ``n_scenes`` scenes' worth of examples on Ray (:func:`generate_reports`) and write the dataset."""
    from .dataset import write_dataset

    started = time.perf_counter()
    reports, used = generate_reports(n_scenes, calls_per_scene, seed, workers, progress, ray_address)
    examples = [e for r in reports for e in r.examples]
    if not examples:
        raise RuntimeError("no examples were generated")
    write_dataset(
        out, rgbd=np.stack([e.rgbd for e in examples]), proprio=np.stack([e.proprio for e in examples]),
        tactile=np.stack([e.tactile for e in examples]), call=np.stack([e.call for e in examples]),
        label=np.array([e.label for e in examples]), scene_id=np.array([e.scene_id for e in examples]),
    )
    summary = {
        "examples": len(examples), "scenes": n_scenes, "workers": used,
        "wall_s": round(time.perf_counter() - started, 1),
        "labels": dict(Counter(OUTCOMES[e.label] for e in examples)),
        "reasons": dict(Counter(e.reason for e in examples)),
        "tools": dict(Counter(e.tool for e in examples)),
    }
    out.with_suffix(".json").write_text(__import__("json").dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ctm-mcp-datagen", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="dataset .npz to write")
    p.add_argument("--scenes", type=int, default=200)
    p.add_argument("--calls", type=int, default=20, help="calls tried per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None,
                   help="scenes at once (Ray workers); default one per CPU of the Ray cluster (locally: per core)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="join this Ray cluster (e.g. HEAD:6379) instead of starting Ray on this machine")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        p.error("--workers must be at least 1")
    try:
        summary = generate(args.scenes, args.calls, args.seed, args.workers, args.out, not args.no_progress,
                           args.ray_address)
    except RuntimeError as exc:
        print(f"ctm-mcp-datagen: error: {exc}", file=sys.stderr)
        return 1
    print(__import__("json").dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
