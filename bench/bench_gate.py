"""Gate latency on CPU, and batched branches against the same branches one at a time.

    python bench/bench_gate.py [--preset paper] [--threads 1] [--iters 300]

Measures, with random inputs of the right shapes (no rendering) and untrained weights:

* ``CTMGate.decide``: p50 / p99 wall time of one committed decision (encoder + halting + consensus + carry). Untrained
  certainty stays far below ε, so every decision runs all slabs: the worst case of the halting loop.
* the perception encoder alone and the tick-slab core alone (max_slabs × L ticks, certainty read after each slab);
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

from ctm_mcp.ctm import ContinuousThoughtMachine, CTMConfig, CTMGate, GateInputs
from ctm_mcp.ctm.consensus import consensus_merge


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


def core(model: ContinuousThoughtMachine, f: torch.Tensor, branches: torch.Tensor | None) -> torch.Tensor:
    """The runtime's tick-slab loop without the deadline: all slabs, certainty and consensus after each."""
    cfg = model.config
    ctx = model.context(f)
    z, h = model.starts(model.start_state(1), branches=branches, noise=False)
    sync = model.synchrony.init_state(1, z.shape[1])
    merged = f
    for _ in range(cfg.max_slabs):
        for _ in range(cfg.ticks_per_slab):
            z, h, sync = model.tick(z, h, sync, ctx)
        s = model.synchrony.read(sync)
        _, c = model.readout(s)
        merged = consensus_merge(s, c)
        model.readout(merged)
    return merged


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--iters", type=int, default=300)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    cfg = CTMConfig.preset(args.preset)
    gate = CTMGate(config=cfg)
    pool = [GateInputs.random(cfg, 1, torch.Generator().manual_seed(i)) for i in range(32)]
    it = iter(range(10**9))

    def decide() -> None:
        gate.decide(pool[next(it) % len(pool)], deadline_s=math.inf)

    rows: list[tuple[str, tuple[float, float, float]]] = []
    rows.append(("CTMGate.decide (commit, all slabs)", percentiles(decide, args.iters)))
    slabs = statistics.mean(gate.decide(x, deadline_s=math.inf, commit=False).slabs for x in pool)

    model = gate.model
    x0 = pool[0]
    with torch.inference_mode():
        f = model.encode(x0)
        rows.append(("perception encoder", percentiles(lambda: model.encode(x0), args.iters)))
        batched = percentiles(lambda: core(model, f, None), args.iters)
        singles = [torch.tensor([k]) for k in range(cfg.n_branches)]
        one_by_one = percentiles(lambda: [core(model, f, b) for b in singles], args.iters)
    rows.append((f"core, K={cfg.n_branches} batched", batched))
    rows.append((f"core, K={cfg.n_branches} one by one", one_by_one))

    print(f"CTM gate benchmark: preset {args.preset!r}, torch {torch.__version__}, {args.threads} thread(s), "
          f"{args.iters} iterations")
    print(f"D={cfg.n_neurons} P={cfg.n_pairs} M={cfg.memory} r={cfg.rank} K={cfg.n_branches} "
          f"{cfg.max_slabs} slabs x {cfg.ticks_per_slab} ticks; mean slabs per decision {slabs:.2f}")
    print(f"{'what':<40}{'p50 ms':>10}{'p99 ms':>10}{'mean ms':>10}")
    for name, (p50, p99, mean) in rows:
        print(f"{name:<40}{p50:>10.3f}{p99:>10.3f}{mean:>10.3f}")
    print(f"one-by-one / batched (p50): {one_by_one[0] / batched[0]:.2f}x")
    target = rows[0][1][0]
    print(f"decide p50 {target:.2f} ms: {'meets' if target <= 5.0 else 'misses'} the 5 ms target")


if __name__ == "__main__":
    main()
