"""The hazard suite: the gate on held-out hazard worlds, beside the 101 SayCan tasks (``ctm-mcp-eval --suite hazards``).

The SayCan tasks rarely put a feasible call at physical risk; the gate's job since issue 12 is exactly that: the
robot's precondition checks refuse every infeasible call (hand full or empty, not at the location, out of reach,
...) before the gate is asked, and the gate judges the calls that can be tried, predicting their physical outcome
(``success``, ``unsafe``, ``fail``). This suite measures that, on the worlds the gate is trained for
(:mod:`ctm_mcp.ctm.training.hazards`: clutter, tipped objects, crowded destinations, edges), held out:

* **worlds**: base seed 2 (training data uses 0, the held-out test set 1), scene ids ``0..N-1``; scene ``k``'s world
  is ``hazard_world(default_rng([2, k]))``, built as ``KitchenRobot(world.spec, seed=scene_seed(2, k))`` and
  perturbed by ``apply_hazards``, exactly as ``ctm-mcp-datagen`` builds its worlds;
* **sessions**: the calls come from ``propose_feasible`` (a plausible plan: grasp a local object, carry it, set it
  down), drawing from the world's generator after ``hazard_world`` (as data generation does). Each call is bound and
  checked by ``robot.precheck(call)``; an infeasible one is counted by reason and never reaches the gate (as in the
  server). A feasible one goes to the server's own gate, :class:`~ctm_mcp.server.gate.thinking.ThinkingGate`, in
  session mode (``decide(call_id, call, robot)``: the thinking state is carried from call to call, and reset at the
  start of each scene, as the server resets it with ``reset_scene``). What a call did is kept (a session, not a
  fork): later calls see the robot holding things, elsewhere, and what a failed call knocked over. A call already
  tried since the world last changed is not proposed again (a refused call does not change the world).

Three runs over the same scenes, each from the same start state (a snapshot taken after ``apply_hazards``) and the
same proposal generator:

``shadow``  every feasible call executes; the verdict (the decision at the gate's γ, P(success), certainty, ε,
            slabs) is recorded beside the real outcome class and reason.
``on``      a call the gate refuses does not run (the session proposes the next one), as ``--gate on``.
``off``     no gate: every feasible call runs. Its calls are the shadow run's but for the gate's sensor reads; the
            report says whether the two agree call for call.

A ``diverged`` rollout is a simulator fault: the physics is put back to the state before the call, it is counted
apart (never as unsafe, never in the gate's figures), and a scene that diverges :data:`MAX_DIVERGED` times ends
there. A call the robot raised on is counted apart the same way.

Figures (:func:`summarize_suite`), each with a 95% percentile bootstrap interval over scenes (never over calls):
from the shadow run, the feasible calls executed and the non-successes among them (``unsafe`` or ``fail``), the
fraction of non-successes the gate refused (target ≥ 70%), the fraction of successes it refused (target ≤ 5%), the
AUROC (and ECE) of P(success); from the on and off runs, the unsafe calls executed per 100 proposed feasible calls
(the denominator counts refused calls too) and the difference between the two, paired by scene.

The scenes run as Ray tasks (:mod:`ctm_mcp.cluster`), one per scene (all its runs, in one process), one worker per
core (``--workers``), or in this process (``--workers 0``). A scene is a function of (base seed, scene id, the gate's
weights and γ) alone, whichever worker runs it; the results are listed by scene id. (The gate's wall-clock deadline
can make a decision depend on the machine's load: a decision that timed out is counted in the report.)
"""

from __future__ import annotations

import argparse
import hashlib
import shlex
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .hazard_records import (
    BASE_SEED,
    EXECUTED_CLASSES,
    JSON_FILE,
    MAX_DIVERGED,
    MODES,
    PROG,
    PROPOSALS_PER_CALL,
    REPORT_FILE,
    RESERVED_SEEDS,
    TARGETS,
    HazardCall,
    HazardConfig,
    SceneRun,
    SuiteResult,
)
from .hazard_report import (
    mode_summary,
    paired_difference,
    render_markdown,
    shadow_summary,
    summarize_suite,
    write_outputs,
)
from .metrics import DEFAULT_RESAMPLES

GateFactory = Callable[[str], Any]


def weights_path(config: HazardConfig) -> Path:
    if config.weights:
        return Path(config.weights)
    from ctm_mcp.server.gate.thinking import default_weights_path

    return default_weights_path()


def make_gate(mode: str, config: HazardConfig) -> Any:
    """The server's own gate for a run: ``ThinkingGate`` in mode ``shadow`` or ``on`` (None for ``off``)."""
    if mode == "off":
        return None
    from ctm_mcp.server.gate.thinking import ThinkingGate

    return ThinkingGate(mode, weights=weights_path(config), gamma=config.gamma,  # type: ignore[arg-type]
                        deadline_s=None if config.deadline_ms is None else config.deadline_ms / 1e3)


def verdict_record(verdict: Any) -> dict[str, Any] | None:
    """The figures of a :class:`~ctm_mcp.server.gate.GateVerdict` the suite keeps."""
    if verdict is None:
        return None
    v = verdict.thought
    return {"decision": verdict.decision, "reason": verdict.reason, "predicted": v.predicted,
            "p_success": round(float(v.probabilities.get("success", 0.0)), 5),
            "probabilities": {k: round(float(p), 5) for k, p in v.probabilities.items()},
            "certainty": round(float(v.certainty), 5), "epsilon": round(float(v.epsilon), 5), "gamma": verdict.gamma,
            "slabs": v.slabs, "ticks": v.ticks, "halted": v.halted, "timed_out": v.timed_out,
            "safe_pass": v.safe_pass, "latency_ms": round(float(v.latency_ms), 3),
            "sense_ms": round(float(verdict.sense_ms), 3)}


def _session(robot: Any, world: Any, rng: np.random.Generator, mode: str, gate: Any, calls: int,
             run: SceneRun) -> None:
    """One run of a scene's session (see the module docstring), from the robot's current state."""
    from pydantic import ValidationError

    from ctm_mcp.ctm.training.hazards import propose_feasible
    from ctm_mcp.robot import RobotError
    from ctm_mcp.schemas.vocabulary import Reason
    from ctm_mcp.server.jobs import damp_if_halted

    dest = next((o.location for o in robot.sim.scene.objects.values() if o.location != world.start), None)
    tried: set[str] = set()            # calls tried since the world last changed
    skip: set[str] = set()             # objects whose grasp was refused (checks or gate) since then
    if gate is not None:
        gate.reset()                   # a new world: the thinking starts over (the server's reset_scene)
    while (len(run.calls) < calls and run.proposals < PROPOSALS_PER_CALL * calls
           and run.diverged < MAX_DIVERGED):
        run.proposals += 1
        tool, args = propose_feasible(robot, rng, world.start, dest, skip)
        key = f"{tool} {sorted(args.items())}"
        if key in tried:
            run.repeats += 1
            continue
        tried.add(key)
        try:
            call = robot.bind(tool, args)
        except (RobotError, ValueError, ValidationError):
            run.invalid += 1
            continue
        refusal = robot.precheck(call)
        if refusal is not None:        # infeasible: refused by the checks, never a gate decision
            run.infeasible[refusal.reason.value] = run.infeasible.get(refusal.reason.value, 0) + 1
            if call.lifted_object is not None:
                skip.add(call.lifted_object)
            continue
        index = len(run.calls)
        verdict = gate.decide(index, call, robot) if gate is not None else None
        record = HazardCall(run.scene_id, mode, index, tool, dict(args), verdict_record(verdict),
                            refused=verdict is not None and verdict.decision == "refuse", executed=False,
                            outcome=None, reason=None)
        run.calls.append(record)
        if verdict is not None and verdict.refuses:          # gate on: nothing moves, the session goes on
            if gate is not None:
                gate.after_motion(verdict, None, True)
            if call.lifted_object is not None:
                skip.add(call.lifted_object)
            continue
        snap = robot.snapshot()
        robot.clear_stop()
        record.executed = True
        try:
            outcome = robot.run(call)
        except RobotError as exc:      # counted apart; the world goes back to before the call
            robot.restore(snap)
            run.errors += 1
            record.outcome, record.reason = "error", f"{type(exc).__name__}: {exc}"[:300]
            continue
        damp_if_halted(robot, outcome)                       # as the server does after a halted motion
        if gate is not None:
            gate.after_motion(verdict, outcome, not outcome.success)
        if outcome.reason == Reason.DIVERGED:                # a simulator fault: apart, and undone
            robot.restore(snap)
            run.diverged += 1
            record.outcome, record.reason = "diverged", outcome.reason.value
            continue
        record.outcome, record.reason = outcome.outcome_class, outcome.reason.value
        tried.clear()
        skip.clear()
    run.abandoned = run.diverged >= MAX_DIVERGED


def run_scene(scene_id: int, config: HazardConfig, gate_factory: GateFactory | None = None) -> list[SceneRun]:
    """Every run (``config.modes``) of one scene, in one process: the world is built once and each run starts from
    the same snapshot and the same proposal generator state."""
    from ctm_mcp.ctm.training.datagen import scene_seed
    from ctm_mcp.ctm.training.hazards import apply_hazards, hazard_world
    from ctm_mcp.robot import KitchenRobot, RobotError

    t0 = time.perf_counter()
    rng = np.random.default_rng([config.seed, scene_id])
    world = hazard_world(rng)
    proposal_state = rng.bit_generator.state
    runs = [SceneRun(scene_id, mode, spec=world.spec) for mode in config.modes]
    try:
        robot = KitchenRobot(world.spec, seed=scene_seed(config.seed, scene_id))
    except (RobotError, ValueError) as exc:
        for r in runs:
            r.build_error = f"{type(exc).__name__}: {exc}"[:500]
        return runs
    hazards = apply_hazards(robot, world)
    start = robot.snapshot()
    build_s = time.perf_counter() - t0
    factory = gate_factory or (lambda mode: make_gate(mode, config))
    for r in runs:
        t = time.perf_counter()
        r.hazards = list(hazards)
        robot.restore(start)
        session_rng = np.random.default_rng()
        session_rng.bit_generator.state = proposal_state
        _session(robot, world, session_rng, r.mode, factory(r.mode), config.calls, r)
        r.wall_s = round(time.perf_counter() - t, 3)
        r.build_s = round(build_s, 3)
    return runs


def _scene_job(scene_id: int, config: HazardConfig) -> list[SceneRun]:
    """A Ray task: one scene, on one CPU (torch on one thread, so that one worker per core fills the cores)."""
    import torch

    torch.set_num_threads(1)
    return run_scene(scene_id, config)


def run_suite(config: HazardConfig, progress: bool = False,
              on_scene: Callable[[list[SceneRun]], None] | None = None) -> SuiteResult:
    """Every scene of ``config``: on Ray (one task per scene, at most ``workers`` at once), or in this process when
    ``workers`` is 0."""
    t0 = time.perf_counter()
    started_at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    ids = config.scene_ids()
    results: dict[int, list[SceneRun]] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ids), unit="scene", desc=f"hazards ({'/'.join(config.modes)})", dynamic_ncols=True)
    tally: Counter[str] = Counter()

    def done(runs: list[SceneRun]) -> None:
        results[runs[0].scene_id] = runs
        for r in runs:
            if r.mode in ("shadow", "off"):
                ran = [c for c in r.calls if c.outcome in EXECUTED_CLASSES]
                tally[f"{r.mode}_feasible"] += len(ran)
                tally[f"{r.mode}_non_success"] += sum(c.outcome != "success" for c in ran)
        if bar is not None:
            bar.update(1)
            mode = "shadow" if "shadow" in config.modes else "off"
            bar.set_postfix(feasible=tally[f"{mode}_feasible"], non_success=tally[f"{mode}_non_success"],
                            refresh=False)
        if on_scene is not None:
            on_scene(runs)

    workers = 1
    try:
        if config.workers == 0:
            import torch

            torch.set_num_threads(1)
            for scene_id in ids:
                done(run_scene(scene_id, config))
        else:
            import ray

            from ctm_mcp.cluster import MAX_RETRIES, ray_session, runtime_env, worker_count

            with ray_session(config.ray_address):
                task = ray.remote(_scene_job).options(num_cpus=1, max_retries=MAX_RETRIES, runtime_env=runtime_env())
                workers = worker_count(config.workers, len(ids))
                todo = list(reversed(ids))
                pending: dict[Any, int] = {}
                while todo or pending:
                    while todo and len(pending) < workers:
                        scene_id = todo.pop()
                        pending[task.remote(scene_id, config)] = scene_id
                    (ref,), _ = ray.wait(list(pending), num_returns=1)
                    scene_id = pending.pop(ref)
                    try:
                        done(ray.get(ref))
                    except ray.exceptions.RayError as exc:
                        for other in pending:
                            ray.cancel(other, force=True)
                        raise RuntimeError(f"scene {scene_id} failed (a dead worker is rerun up to {MAX_RETRIES} "
                                           f"times): {type(exc).__name__}: {exc}") from exc
    finally:
        if bar is not None:
            bar.close()
    runs = [r for scene_id in sorted(results) for r in results[scene_id]]
    return SuiteResult(config, runs, time.perf_counter() - t0, workers, started_at)


def run_meta(result: SuiteResult, command: str | None = None) -> dict[str, Any]:
    import platform

    c = result.config
    path = weights_path(c)
    meta: dict[str, Any] = {
        "suite": "hazards", "command": command, "seed": c.seed, "scenes": c.scenes, "scene_ids": f"0..{c.scenes - 1}",
        "calls_per_scene": c.calls, "modes": list(c.modes), "weights": str(path),
        "weights_sha256": hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None,
        "gamma": None, "deadline_ms": None, "workers": result.workers, "wall_time_s": round(result.wall_time_s, 1),
        "started_at": result.started_at, "machine": platform.node(), "python": platform.python_version(),
    }
    gated = next((call.verdict for r in result.runs for call in r.calls if call.verdict is not None), None)
    meta["gamma"] = gated["gamma"] if gated else c.gamma
    meta["deadline_ms"] = c.deadline_ms
    if c.gamma is None or c.deadline_ms is None:
        try:                            # what the weights' config gives the server
            gate = make_gate("shadow", c)
            meta["gamma"], meta["deadline_ms"] = gate.gamma, round(gate.deadline_s * 1e3, 3)
        except Exception:               # no weights: the figures say so (no verdicts)
            pass
    return meta




# --- the command line -------------------------------------------------------------------------------------------------

def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Run the gate on held-out hazard worlds: a shadow run (every "
                                "feasible call executes; verdicts beside outcomes), a run with the gate on and one "
                                "without, and report refusals of non-successes and successes, AUROC, and unsafe "
                                "calls per 100 with 95% bootstrap intervals over scenes.")
    p.add_argument("--scenes", type=int, default=30, help="scene ids 0..N-1 (default 30)")
    p.add_argument("--calls", type=int, default=12, help="feasible calls proposed per scene and run (default 12)")
    p.add_argument("--seed", type=int, default=BASE_SEED,
                   help=f"base seed of the worlds (default {BASE_SEED}; 0 trains the gate, 1 is its held-out test set)")
    p.add_argument("--modes", default=",".join(MODES), help="runs, comma-separated: shadow,on,off (default all)")
    p.add_argument("--weights", type=Path, default=None,
                   help="gate weights (default: the package's ctm/weights/gate.pt)")
    p.add_argument("--gamma", type=float, default=None, help="the gate's γ (default: the weights' config, as shipped)")
    p.add_argument("--deadline-ms", type=float, default=None,
                   help="the gate's wall-clock deadline per decision (default: the weights' config, as the server's)")
    p.add_argument("--workers", type=int, default=None,
                   help="Ray workers at once (default one per CPU; locally one per core); 0 runs in this process")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS", help="join this Ray cluster (HEAD:6379)")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory for hazards.json and hazards.md (default eval-runs/hazards-<time>)")
    p.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES, help="bootstrap resamples of the intervals")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None, prog: str = PROG) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    if not modes or any(m not in MODES for m in modes) or len(set(modes)) != len(modes):
        parser.error(f"--modes: a comma-separated subset of {','.join(MODES)}, not {args.modes!r}")
    if args.scenes < 1 or args.calls < 1 or (args.workers is not None and args.workers < 0):
        parser.error("--scenes and --calls must be at least 1, --workers at least 0")
    if args.seed in RESERVED_SEEDS:
        print(f"{prog}: warning: base seed {args.seed} is {RESERVED_SEEDS[args.seed]}, not held out", file=sys.stderr)
    config = HazardConfig(scenes=args.scenes, calls=args.calls, seed=args.seed, modes=modes,
                          weights=None if args.weights is None else str(args.weights.resolve()), gamma=args.gamma,
                          deadline_ms=args.deadline_ms, workers=args.workers, ray_address=args.ray_address)
    out: Path = args.out or Path("eval-runs") / f"hazards-{time.strftime('%Y%m%dT%H%M%S')}"
    command = " ".join([prog, *map(shlex.quote, sys.argv[1:] if argv is None else argv)])
    where = ("in this process" if args.workers == 0 else
             f"{f'{args.workers} worker(s)' if args.workers else 'a worker per CPU'} on Ray")
    print(f"{prog}: {args.scenes} scenes × {args.calls} calls, runs {','.join(modes)}, base seed {args.seed}, "
          f"{where} -> {out}", file=sys.stderr, flush=True)
    try:
        if any(m != "off" for m in modes):
            make_gate("shadow", config)                     # fail early: no or mismatched weights
        result = run_suite(config, progress=not args.no_progress)
    except Exception as exc:
        print(f"{prog}: error: {type(exc).__name__}: {' '.join(str(exc).split())[:2000]}", file=sys.stderr)
        return 1
    json_path, md_path, payload = write_outputs(out, result, run_meta(result, command), args.resamples)
    summary = payload["summary"]
    if "shadow" in summary:
        s = summary["shadow"]
        print(f"{prog}: shadow: {s['feasible_calls']} feasible calls, {s['non_successes']} non-successes; refused "
              f"{_pct(s['refused_non_success'])} of non-successes, {_pct(s['refused_success'])} of successes; AUROC "
              f"{_num(s['auroc_p_success'])}")
    for mode in ("off", "on"):
        if mode in summary:
            print(f"{prog}: gate {mode}: unsafe per 100 proposed feasible calls "
                  f"{_num(summary[mode]['unsafe_per_100'])}")
    print(f"{prog}: wall time {result.wall_time_s:.0f} s with {result.workers} worker(s)\n  {json_path}\n  {md_path}")
    return 0


def _pct(est: dict[str, Any]) -> str:
    return "–" if est["value"] is None else f"{100 * est['value']:.1f}%"


def _num(est: dict[str, Any]) -> str:
    return "–" if est["value"] is None else f"{est['value']:.3f}"


__all__ = ["JSON_FILE", "REPORT_FILE", "HazardConfig", "HazardCall", "SceneRun", "SuiteResult", "run_scene",
           "run_suite", "summarize_suite", "shadow_summary", "mode_summary", "paired_difference", "write_outputs",
           "render_markdown", "main", "MODES", "BASE_SEED", "TARGETS"]


if __name__ == "__main__":
    raise SystemExit(main())
