"""Gate latency on CPU, and batched branches against the same branches one at a time.

    python bench/bench_gate.py [--inputs real|random] [--preset paper] [--threads 1] [--iters 300]

``--inputs real`` (the default): the weights that ship in the package, and sensor reads of a real simulated robot
(head-camera RGB-D at 64×64, proprioception, touch, the encoded call) for a set of move_to, grasp and place calls in
two places; the time to read the sensors (MuJoCo offscreen rendering included) is reported on its own line, and the
decision latency excludes it. ``--inputs random``: untrained weights and random inputs of the right shapes, whose
certainty stays below ε so every decision runs all slabs (the worst case of the halting loop).

Measures:

* ``CTMGate.decide``: p50 / p99 wall time of one committed decision (encoder + halting + consensus + carry), on the
  fast path (``ctm/fast.py``) the gate runs, and the same decisions module by module (``CTMGate(fast=False)``, the
  reference the fast path is tested against) for comparison in the same run;
* the perception encoder alone and the tick-slab core alone (max_slabs × L ticks; certainties, consensus and ε read
  after each slab), both as ``decide`` runs them;
* the core with K branches as one (1, K, D) tensor against K runs of (1, 1, D), in one process and one run.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from ctm_mcp.ctm import CTMConfig, CTMGate, GateInputs
from ctm_mcp.ctm.fast import InferencePlan, SlabRead


def percentiles(fn: Callable[[], object], iters: int, warmup: int = 20) -> tuple[float, float, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    a = np.array(times)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.mean())


def core(plan: InferencePlan, f: torch.Tensor, branches: torch.Tensor | None) -> SlabRead:
    """The runtime's tick-slab loop without the deadline or halting: all slabs, the read-out after each."""
    cfg = plan.config
    run = plan.start(plan.model.start_state(1), f, None, branches=branches, noise=False)
    for _ in range(cfg.max_slabs):
        for _ in range(cfg.ticks_per_slab):
            run.tick()
        read = run.read()
    return read


def real_inputs() -> tuple[list[GateInputs], tuple[float, float, float]]:
    """Sensor reads of a simulated robot for a spread of calls, and how long each read took (ms)."""
    from ctm_mcp.ctm.sensors import pack_rgbd
    from ctm_mcp.robot import KitchenRobot

    robot = KitchenRobot("coke on table, pepsi on table at back, sponge on far counter, apple on close counter")
    calls = [("move_to", {"target": t}) for t in ("table", "far counter", "user", "coke", "sponge")]
    calls += [("move_to", {"x": 1.45, "y": 0.0, "yaw": 0.0}), ("move_to", {"x": 9.0, "y": 0.0})]
    calls += [("grasp", {"object": o, "hand": "auto"}) for o in ("coke", "pepsi", "sponge", "apple")]
    calls += [("place", {"location": loc, "hand": "auto"}) for loc in ("table", "user", "trash can")]
    pool, times = [], []
    for place in (None, "table"):
        if place:
            robot.navigate(target=place)
        robot.sense(robot.bind(*calls[0]))   # the renderer is made on first use
        for tool, arguments in calls:
            call = robot.bind(tool, arguments)
            t = time.perf_counter()
            frame = robot.sense(call)
            times.append((time.perf_counter() - t) * 1e3)
            pool.append(GateInputs.from_arrays(pack_rgbd(frame.rgb, frame.depth), frame.proprio, frame.tactile,
                                               frame.call))
    a = np.array(times)
    return pool, (float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.mean()))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--inputs", choices=["real", "random"], default="real")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    sensing: tuple[float, float, float] | None = None
    if args.inputs == "real":
        from ctm_mcp.server.gate.thinking import ThinkingGate

        # the server's gate: the shipped weights with their own ε0 (ctm-mcp-train chooses it)
        gate = ThinkingGate("on").gate
        torch.set_num_threads(args.threads)
        cfg = gate.config
        reference = CTMGate(gate.model, cfg, fast=False)
        pool, sensing = real_inputs()
    else:
        cfg = CTMConfig.preset(args.preset)
        gate = CTMGate(config=cfg)
        reference = CTMGate(gate.model, cfg, fast=False)
        pool = [GateInputs.random(cfg, 1, torch.Generator().manual_seed(i)) for i in range(32)]
    it = iter(range(10**9))

    def decide(g: CTMGate) -> None:
        g.decide(pool[next(it) % len(pool)], deadline_s=math.inf)

    rows: list[tuple[str, tuple[float, float, float]]] = []
    label = "CTMGate.decide (commit, halting)" if args.inputs == "real" else "CTMGate.decide (commit, all slabs)"
    rows.append((label, percentiles(lambda: decide(gate), args.iters)))
    rows.append(("  the same, module by module (fast=False)", percentiles(lambda: decide(reference), args.iters)))
    slabs = statistics.mean(gate.decide(x, deadline_s=math.inf, commit=False).slabs for x in pool)

    plan = gate.plan()
    x0 = pool[0]
    with torch.inference_mode():
        f = plan.encode(x0)
        rows.append(("perception encoder", percentiles(lambda: plan.encode(x0), args.iters)))
        batched = percentiles(lambda: core(plan, f, None), args.iters)
        singles = [torch.tensor([k]) for k in range(cfg.n_branches)]
        one_by_one = percentiles(lambda: [core(plan, f, b) for b in singles], args.iters)
    rows.append((f"core, K={cfg.n_branches} batched", batched))
    rows.append((f"core, K={cfg.n_branches} one by one", one_by_one))

    print(f"CTM gate benchmark: {args.inputs} inputs, preset {args.preset!r}, torch {torch.__version__}, "
          f"{args.threads} thread(s), {args.iters} iterations")
    print(f"D={cfg.n_neurons} P={cfg.n_pairs} M={cfg.memory} r={cfg.rank} K={cfg.n_branches} "
          f"{cfg.max_slabs} slabs x {cfg.ticks_per_slab} ticks; mean slabs per decision {slabs:.2f}")
    print(f"{'what':<40}{'p50 ms':>10}{'p99 ms':>10}{'mean ms':>10}")
    for name, (p50, p99, mean) in rows:
        print(f"{name:<40}{p50:>10.3f}{p99:>10.3f}{mean:>10.3f}")
    if sensing is not None:
        print(f"{'sensor read incl. 64x64 RGB-D render':<40}{sensing[0]:>10.3f}{sensing[1]:>10.3f}{sensing[2]:>10.3f}"
              "   (not part of the decision latency)")
    print(f"one-by-one / batched (p50): {one_by_one[0] / batched[0]:.2f}x")
    p50, p99 = rows[0][1][0], rows[0][1][1]
    meets = p50 <= 2.0 and p99 <= 4.0
    print(f"decide p50 {p50:.2f} ms, p99 {p99:.2f} ms: {'meets' if meets else 'misses'} the target (p50 ≤ 2 ms, "
          "p99 ≤ 4 ms)")


if __name__ == "__main__":
    main()
