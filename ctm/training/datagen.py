"""Labelled examples for the gate, from the simulation: try each feasible call in a forked copy and record what
happened.

For each seeded scene (a hazard world, :mod:`.hazards`: clutter, tipped objects, crowded destinations, edges) the
generator walks the robot through a session of plausible plan steps: go to an object's place, pick it up, carry it,
put it down. Each call is bound and checked by the robot's preconditions first (:meth:`KitchenRobot.precheck`);
an infeasible call is counted by reason and never labelled: the gate never sees such calls. Before a feasible call
the generator reads the sensors and encodes the call; then it takes a snapshot, runs the call for real, labels it
with its outcome class (``success``, ``unsafe``, ``fail``) and either keeps the resulting state (so later calls
see the robot holding things and standing elsewhere, or what a failed call left: an arm halted over a counter, a
neighbour knocked over) or restores the snapshot. A ``diverged`` rollout is a
simulator fault: counted apart, never labelled, and a world that diverges ``MAX_DIVERGED`` times is abandoned.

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
from typing import Any, Sequence

import numpy as np

from ctm_mcp.schemas.vocabulary import EFFECT_MOVE_BASE

from ..config import OUTCOMES

#: A scene whose physics diverges this often is abandoned (its labelled calls are kept).
MAX_DIVERGED = 3
#: How often a call that succeeds is kept (the session goes on from it) rather than undone: a drive, other calls.
KEEP_SUCCESS = {"move": 0.9, "other": 0.55}
#: How often, by default, the session goes on from what a call that did not succeed left. The server's sessions
#: (and the hazard suite's) always do; data that undoes every failure never shows the gate the calls that follow
#: one (an arm halted over a counter makes the next drive collide).
KEEP_FAILED = 0.5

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
    hazards: list[str] = field(default_factory=list)
    infeasible: dict[str, int] = field(default_factory=dict)   # refused by the checks, by reason: never labelled
    diverged: int = 0                                          # simulator faults: never labelled


def scene_seed(base_seed: int, scene_id: int) -> int:
    """The seed of scene ``scene_id``'s world (object placement) under ``base_seed``: a function of the two ids
    alone. With base seed 0 it is the scene id, as it was before base seeds entered it."""
    return (int(base_seed) * 1_000_003 + int(scene_id)) % (2**31)


def generate_scene(scene_id: int, calls: int, base_seed: int, base: str = "planar",
                   keep_failed: float = KEEP_FAILED) -> SceneReport:
    """One scene's session of labelled feasible calls (deterministic in ``scene_id`` and ``base_seed``: its draws
    come from ``default_rng([base_seed, scene_id])`` and its world from :func:`scene_seed`).

    The world is a hazard world (:mod:`.hazards`): clutter, tipped objects, crowded destinations, edges. Each
    proposed call is bound and checked by the robot's preconditions first; an infeasible one is counted and skipped
    (the gate never sees it). A feasible one is sensed, run in a fork (snapshot), labelled with its outcome class,
    and kept (a plan step: later calls see the robot holding things, elsewhere) or undone. A call that did not
    succeed is kept with probability ``keep_failed`` (the robot first damped to rest if a monitor halted it, as the
    server does); with 0 every one is undone, and no draw is made for it (the scenes of earlier data, unchanged).
    A ``diverged`` rollout is a simulator fault, counted apart and never labelled. ``base`` is the robot's body
    (``planar``, ``floating``: a fall is labelled ``unsafe`` like any other unsafe outcome)."""
    from ctm_mcp.ctm.sensors import pack_rgbd
    from ctm_mcp.robot import RobotError, make_robot
    from ctm_mcp.schemas.vocabulary import HALTED_REASONS

    from .hazards import apply_hazards, hazard_world, propose_feasible

    started = time.perf_counter()
    rng = np.random.default_rng([base_seed, scene_id])
    world = hazard_world(rng)
    report = SceneReport(scene_id, world.spec)
    try:
        robot = make_robot(world.spec, scene_seed(base_seed, scene_id), base)
    except (RobotError, ValueError):
        report.wall_s = time.perf_counter() - started
        return report
    report.hazards = apply_hazards(robot, world)
    dest = next((o.location for o in robot.sim.scene.objects.values() if o.location != world.start), None)
    refused: set[str] = set()       # objects the checks refused a grasp of, since the world last changed
    tried: set[str] = set()         # calls already tried from this state
    for _ in range(calls * 3):
        if len(report.examples) >= calls or report.diverged >= MAX_DIVERGED:
            break                      # enough; or a world the physics keeps failing in: the rest of it is dropped
        tool, args = propose_feasible(robot, rng, world.start, dest, refused)
        key = f"{tool} {sorted(args.items())}"
        if key in tried:
            continue                               # the same call from the same state: nothing new to learn
        tried.add(key)
        try:
            call = robot.bind(tool, args)
        except (RobotError, ValueError):
            continue
        refusal = robot.precheck(call)
        if refusal is not None:
            report.infeasible[refusal.reason.value] = report.infeasible.get(refusal.reason.value, 0) + 1
            if call.lifted_object is not None:
                refused.add(call.lifted_object)    # not a grasp of it again until the world changes
            continue
        frame = robot.sense(call)
        snap = robot.snapshot()
        try:
            outcome = robot.run(call)
        except (RobotError, ValueError):
            robot.restore(snap)
            continue
        robot.clear_stop()
        if outcome.reason.value == "diverged":
            report.diverged += 1
            robot.restore(snap)
            continue
        report.examples.append(Example(
            rgbd=pack_rgbd(frame.rgb, frame.depth), proprio=frame.proprio, tactile=frame.tactile, call=frame.call,
            label=OUTCOMES.index(outcome.outcome_class), scene_id=scene_id, tool=tool, reason=outcome.reason.value,
        ))
        if outcome.success:
            keep = rng.random() < KEEP_SUCCESS["move" if call.tool.effect == EFFECT_MOVE_BASE else "other"]
        else:
            keep = keep_failed > 0 and rng.random() < keep_failed
        if not keep:
            robot.restore(snap)
            continue
        if outcome.reason in HALTED_REASONS:
            robot.stop()                           # damped to rest where it halted, as the server does
        refused.clear()
        tried.clear()
    report.wall_s = time.perf_counter() - started
    return report


def _scene_job(scene_id: int, calls: int, base_seed: int, base: str = "planar",
               keep_failed: float = KEEP_FAILED) -> SceneReport:
    """A Ray task: one scene, on one CPU (torch on one thread, so that one worker per core fills the cores)."""
    import torch

    torch.set_num_threads(1)
    return generate_scene(scene_id, calls, base_seed, base, keep_failed)


def generate_reports(n_scenes: int, calls_per_scene: int, seed: int, workers: int | None = None,
                     progress: bool = True, ray_address: str | None = None,
                     first_scene: int = 0, base: str = "planar",
                     keep_failed: float = KEEP_FAILED,
                     scene_ids: Sequence[int] | None = None) -> tuple[list[SceneReport], int]:
    """Every scene's report, in scene-id order, from Ray tasks (at most ``workers`` at once; default one per CPU of
    the cluster), and how many ran at once. The scenes are ``first_scene`` .. ``first_scene + n_scenes - 1``, or
    exactly ``scene_ids`` when given (``n_scenes`` and ``first_scene`` are then not read). A scene whose worker
    died more than ``MAX_RETRIES`` times, or that
    raised, stops the run with a :class:`RuntimeError` naming it."""
    import ray
    from tqdm import tqdm

    from ctm_mcp.cluster import MAX_RETRIES, ray_session, runtime_env, worker_count

    ids = sorted(set(int(i) for i in scene_ids)) if scene_ids is not None else \
        range(first_scene, first_scene + n_scenes)
    jobs = [(scene_id, calls_per_scene, seed, base, keep_failed) for scene_id in ids]
    reports: list[SceneReport] = []
    with ray_session(ray_address):
        task = ray.remote(_scene_job).options(num_cpus=1, max_retries=MAX_RETRIES, runtime_env=runtime_env())
        limit = worker_count(workers, len(jobs))
        todo = list(reversed(jobs))
        pending: dict[Any, tuple[int, int, int, str, float]] = {}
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
             progress: bool = True, ray_address: str | None = None, first_scene: int = 0,
             base: str = "planar", keep_failed: float = KEEP_FAILED,
             scene_ids: Sequence[int] | None = None) -> dict[str, Any]:
    """Generate ``n_scenes`` scenes' worth of examples (or exactly ``scene_ids``) on Ray (:func:`generate_reports`)
    and write the dataset."""
    from .dataset import write_dataset

    started = time.perf_counter()
    reports, used = generate_reports(n_scenes, calls_per_scene, seed, workers, progress, ray_address, first_scene,
                                     base, keep_failed, scene_ids)
    examples = [e for r in reports for e in r.examples]
    if not examples:
        raise RuntimeError("no examples were generated")
    from ctm_mcp.schemas.vocabulary import GATED_TOOLS, Reason

    reasons = [r.value for r in Reason]
    write_dataset(
        out, rgbd=np.stack([e.rgbd for e in examples]), proprio=np.stack([e.proprio for e in examples]),
        tactile=np.stack([e.tactile for e in examples]), call=np.stack([e.call for e in examples]),
        label=np.array([e.label for e in examples]), scene_id=np.array([e.scene_id for e in examples]),
        extra={"tool": np.array([GATED_TOOLS.index(e.tool) for e in examples], np.int64),
               "reason": np.array([reasons.index(e.reason) for e in examples], np.int64)},
    )
    infeasible: Counter[str] = Counter()
    hazards: Counter[str] = Counter()
    for r in reports:
        infeasible.update(r.infeasible)
        hazards.update(set(r.hazards))
    labels = Counter(OUTCOMES[e.label] for e in examples)
    summary = {
        "examples": len(examples), "scenes": len(reports),
        **({"scene_ids": [r.scene_id for r in reports]} if scene_ids is not None else {"first_scene": first_scene}),
        "seed": seed, "base": base,
        "keep_failed": keep_failed, "workers": used,
        "wall_s": round(time.perf_counter() - started, 1),
        "labels": dict(labels),
        "not_success_fraction": round(1 - labels["success"] / len(examples), 4),
        "reasons": dict(Counter(e.reason for e in examples)),
        "tools": dict(Counter(e.tool for e in examples)),
        "refused_by_checks": dict(infeasible),
        "diverged_not_labelled": int(sum(r.diverged for r in reports)),
        "scenes_with_hazard": dict(hazards),
        "scenes_without_examples": int(sum(not r.examples for r in reports)),
    }
    out.with_suffix(".json").write_text(__import__("json").dumps(summary, indent=2))
    return summary


def _scene_id_list(text: str) -> list[int]:
    """``--scene-ids``: comma-separated non-negative scene ids."""
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of scene ids: {text!r}") from None
    if not ids or min(ids) < 0:
        raise argparse.ArgumentTypeError("--scene-ids needs at least one scene id, none negative")
    return ids


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ctm-mcp-datagen", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="dataset .npz to write")
    p.add_argument("--scenes", type=int, default=200)
    p.add_argument("--calls", type=int, default=20, help="calls tried per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--first-scene", type=int, default=0,
                   help="scene ids FIRST .. FIRST+SCENES-1 (generate a large set in parts; each scene is the same "
                        "whichever part it is in)")
    p.add_argument("--scene-ids", type=_scene_id_list, default=None, metavar="ID,ID,...",
                   help="exactly these scene ids instead of --first-scene/--scenes (e.g. a weights file's validation "
                        "scenes, its metadata's val_scene_ids)")
    p.add_argument("--workers", type=int, default=None,
                   help="scenes at once (Ray workers); default one per CPU of the Ray cluster (locally: per core)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="join this Ray cluster (e.g. HEAD:6379) instead of starting Ray on this machine")
    p.add_argument("--base", choices=("planar", "floating"), default="planar",
                   help="the robot's body the calls run on (default planar, the server's default)")
    p.add_argument("--keep-failed", type=float, default=KEEP_FAILED, metavar="P",
                   help="how often the session goes on from what a call that did not succeed left, instead of "
                        f"undoing it (default {KEEP_FAILED}; 0: undo every one, as data made before this option)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        p.error("--workers must be at least 1")
    if not 0.0 <= args.keep_failed <= 1.0:
        p.error("--keep-failed must lie in [0, 1]")
    try:
        summary = generate(args.scenes, args.calls, args.seed, args.workers, args.out, not args.no_progress,
                           args.ray_address, args.first_scene, args.base, args.keep_failed, args.scene_ids)
    except RuntimeError as exc:
        print(f"ctm-mcp-datagen: error: {exc}", file=sys.stderr)
        return 1
    print(__import__("json").dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
