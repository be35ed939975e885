"""Real-time factor of a full navigate–grasp–place sequence, and where each control step's time goes.

    python bench/bench_robot.py [--repeats 3] [--solver daqp-direct|daqp|proxqp] [--no-log-figure]
                                [--log-cpus one|all|both] [--log-writer process|thread|both]
                                [--base planar|floating] [--joint-state-hz HZ]

Prints the simulated and wall time of each skill, the real-time factor of the whole sequence (best of the
repeats), and the mean time per control step spent in MuJoCo's step, in Pinocchio, in the arm QP (per solve and
per step) and in the rest of the controller and monitors, and the mean number of MuJoCo contacts. Runs on one core
(the thread pools of NumPy's BLAS are limited to one thread before NumPy loads).

With ``--base floating`` the same sequence runs on the free-floating G1 (walking on the policy, standing and
manipulating on the contact QP); the per-step split is then the standing QP's (the planar controller's split and
the arm-QP comparison are the planar body's).

Then the same sequence as the server runs it, side by side with the MCAP session log off and on: a
``RobotSession`` (the robot thread, the dispatcher's telemetry observers: joint states at 100 Hz, object poses and
the 3D scene at 20 Hz) with ``log_dir=None``, and ones writing a real ``SessionLog`` (the server's options, the 3D
scene's topics) to a temporary directory, with the writer in a process of its own (the server's default) and on a
thread of this process. Pinned to one CPU (a loaded machine: the writer, thread or process, competes with the
control loop for the same core), then on every CPU the process may use (the writer process on a core of its own).
Prints the real-time factors and the log's share of the motion wall time, (wall_on − wall_off) / wall_on, best of
the repeats each, and the same share of this process's CPU time.
"""

from __future__ import annotations

import argparse
import functools
import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import tempfile
import time
from pathlib import Path

import numpy as np
from ctm_mcp.robot import KitchenRobot, make_robot
from ctm_mcp.robot.control.arm_qp import DEFAULT_SOLVER, ArmInverseDynamicsQP

SEQUENCE = (("navigate", {"target": "table"}), ("grasp", {"object": "coke"}),
            ("navigate", {"target": "user"}), ("place", {"location": "user"}))


def run_sequence(robot) -> tuple[list, float, float]:
    """SEQUENCE on ``robot``: each skill's (name, arguments, reason, sim s, wall s), and the whole wall and sim s."""
    skills = []
    wall0, sim0 = time.perf_counter(), robot.sim_time_s
    for name, kwargs in SEQUENCE:
        w, s = time.perf_counter(), robot.sim_time_s
        outcome = getattr(robot, name)(**kwargs)
        skills.append((name, kwargs, outcome.reason.value, robot.sim_time_s - s, time.perf_counter() - w))
    return skills, time.perf_counter() - wall0, robot.sim_time_s - sim0


def run_floating_once() -> dict:
    robot = make_robot("coke on table, pepsi on table", seed=0, base="floating")
    timings = robot.sim.balance.timings
    skills, wall, sim = run_sequence(robot)
    return {"skills": skills, "wall_s": wall, "sim_s": sim, "qp_steps": timings.steps,
            "qp_us": timings.qp_s / max(1, timings.steps) * 1e6,
            "pinocchio_us": timings.pinocchio_s / max(1, timings.steps) * 1e6,
            "steps": int(round(sim / robot.sim.model.opt.timestep))}


def run_once(solver: str) -> dict:
    robot = KitchenRobot("coke on table, pepsi on table", seed=0)
    for qp in robot.sim.controller.qp.values():
        qp.__init__(qp.tau_max, solver=solver)
    timings = robot.sim.controller.timings
    skills, wall, sim = run_sequence(robot)
    steps = timings.steps
    return {
        "skills": skills, "wall_s": wall, "sim_s": sim, "steps": steps,
        "mujoco_us": timings.mujoco_s / steps * 1e6, "pinocchio_us": timings.pinocchio_s / steps * 1e6,
        "qp_us_per_solve": timings.qp_s / max(1, timings.qp_solves) * 1e6, "qp_us_per_step": timings.qp_s / steps * 1e6,
        "qp_share": timings.qp_solves / steps, "controller_other_us": timings.other_s / steps * 1e6,
        "total_us": wall / steps * 1e6, "contacts": timings.contacts / steps,
    }


def run_session(log_dir: Path | None, base: str = "planar", writer: str = "process",
                joint_state_hz: float = 100.0) -> dict:
    """The sequence through a ``RobotSession`` (what the server runs): each skill a call on the robot thread, the
    telemetry observers installed; the MCAP session log written to ``log_dir`` (None: no log). The wall time is the
    motions' (the log is closed, and its tail flushed, after the clock stops)."""
    from ctm_mcp.server.session import RobotSession

    session = RobotSession.open(scene="coke on table, pepsi on table", seed=0, base=base, log_dir=log_dir,
                                joint_state_hz=joint_state_hz,
                                log_options={"idle_hz": 5.0,    # the server's default --log-idle-hz
                                             "writer": writer})
    try:
        robot = session.robot
        if session.log is not None:
            session.log.sync(30.0)  # the writer (a process: started, its imports done) has written the start state
        sim0 = session.thread.call(lambda: robot.sim_time_s)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for name, kwargs in SEQUENCE:
            outcome = session.thread.call(functools.partial(getattr(robot, name), **kwargs))
            if not outcome.success:
                raise RuntimeError(f"{name} {kwargs}: {outcome.reason.value} (the figure needs the whole sequence)")
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        sim = session.thread.call(lambda: robot.sim_time_s) - sim0
    finally:
        session.close()
    log = session.log
    size = sum(p.stat().st_size for p in log.paths) if log is not None else 0
    return {"wall_s": wall, "cpu_s": cpu, "sim_s": sim, "log_bytes": size,
            "dropped": log.dropped if log is not None else 0}


def log_on_off(repeats: int, one_cpu: bool = True, base: str = "planar",
               writers: tuple[str, ...] = ("process", "thread"),
               joint_state_hz: float = 100.0) -> tuple[dict, dict[str, dict]]:
    """Best of ``repeats`` each, the log off and on with each of ``writers`` (the server's default, a writer
    process, and a writer thread in this process), interleaved (so that a slow stretch of the machine hits all of
    them); pinned to one CPU unless ``one_cpu`` is false (a writer process inherits the pinning: it then shares the
    control loop's CPU). Each result also carries ``best_cpu_s``, the least process CPU time of its repeats (the
    robot thread and the log's writer thread together; a writer process's own CPU time is not in it)."""
    cpus = os.sched_getaffinity(0)
    if one_cpu:
        os.sched_setaffinity(0, {min(cpus)})
    try:
        runs: dict[str, list[dict]] = {"off": [], **{w: [] for w in writers}}
        with tempfile.TemporaryDirectory(prefix="bench_robot_log_") as tmp:
            keys = ["off", *writers]
            for i in range(repeats):
                for key in keys[i % len(keys):] + keys[:i % len(keys)]:  # each repeat in another order
                    runs[key].append(run_session(None, base, joint_state_hz=joint_state_hz) if key == "off"
                                     else run_session(Path(tmp) / f"run{i}-{key}", base, key, joint_state_hz))
    finally:
        os.sched_setaffinity(0, cpus)
    best = {}
    for key, rs in runs.items():
        r = dict(min(rs, key=lambda r: r["wall_s"]))
        r["best_cpu_s"] = min(x["cpu_s"] for x in rs)
        if key != "off":
            # each repeat's share against the run without a log just before it: the median of these pairs is
            # steadier on a shared machine than the best of each (a slow stretch hits both halves of a pair)
            shares = sorted((x["wall_s"] - o["wall_s"]) / x["wall_s"] for x, o in zip(rs, runs["off"]))
            r["paired_shares"] = shares
            r["median_share"] = float(np.median(shares))
        best[key] = r
    off = best.pop("off")
    return off, best


def qp_wrapper_cost(repeats: int = 3000) -> dict[str, float]:
    """One arm QP solved through qpsolvers (daqp, proxqp) and through DAQP's own binding, µs per solve."""
    rng = np.random.default_rng(0)
    n = 7
    args = (rng.normal(size=(6, n)) * 0.3, np.zeros(6), rng.normal(size=6), np.zeros(n),
            np.eye(n) * 0.1 + 0.01, rng.normal(size=n), np.full(n, -100.0), np.full(n, 100.0))
    out = {}
    for solver in ("daqp", "proxqp", "daqp-direct"):
        qp = ArmInverseDynamicsQP(np.full(n, 25.0), solver=solver)
        qp.solve(*args)
        t = time.perf_counter()
        for _ in range(repeats):
            qp.solve(*args)
        out[solver] = (time.perf_counter() - t) / repeats * 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--solver", default=DEFAULT_SOLVER)
    parser.add_argument("--no-log-figure", action="store_true", help="skip the session log on/off comparison")
    parser.add_argument("--log-cpus", choices=("one", "all", "both"), default="both",
                        help="run the log on/off comparison pinned to one CPU (a loaded machine: a writer process "
                             "shares it), on every CPU the process may use, or both (default)")
    parser.add_argument("--log-writer", choices=("process", "thread", "both"), default="both",
                        help="the session log's writer to compare against no log (default both)")
    parser.add_argument("--base", choices=("planar", "floating"), default="planar", help="the robot's body")
    parser.add_argument("--joint-state-hz", type=float, default=100.0, metavar="HZ",
                        help="the joint-state rate of the session runs (the server's --joint-state-hz; default 100)")
    args = parser.parse_args()
    if args.base == "floating":
        floating_main(args)
        return
    runs = [run_once(args.solver) for _ in range(args.repeats)]
    best = min(runs, key=lambda r: r["wall_s"])
    print(f"navigate–grasp–place, QP solver {args.solver}, best of {args.repeats} (wall s: "
          + ", ".join(f"{r['wall_s']:.2f}" for r in runs) + ")")
    _skill_table(best)
    print(f"\nper control step (500 Hz, {best['steps']} steps), µs:")
    print(f"  MuJoCo mj_step         {best['mujoco_us']:7.1f}")
    print(f"  Pinocchio dynamics     {best['pinocchio_us']:7.1f}")
    print(f"  arm QP                 {best['qp_us_per_step']:7.1f}   ({best['qp_us_per_solve']:.1f} per solve, "
          f"solved in {best['qp_share'] * 100:.0f}% of steps)")
    print(f"  rest of the controller {best['controller_other_us']:7.1f}")
    rest = best["total_us"] - best["mujoco_us"] - best["pinocchio_us"] - best["qp_us_per_step"] \
        - best["controller_other_us"]
    print(f"  monitors and skill loop{rest:7.1f}")
    print(f"  total                  {best['total_us']:7.1f}")
    print(f"MuJoCo contacts per step (mean ncon) {best['contacts']:.2f}")
    print("\none arm QP (14 variables), µs per solve:")
    for solver, us in qp_wrapper_cost().items():
        print(f"  {solver:<16} {us:6.1f}")
    log_figure(args)


def floating_main(args: argparse.Namespace) -> None:
    runs = [run_floating_once() for _ in range(args.repeats)]
    best = min(runs, key=lambda r: r["wall_s"])
    print(f"navigate–grasp–place on the floating G1, best of {args.repeats} (wall s: "
          + ", ".join(f"{r['wall_s']:.2f}" for r in runs) + ")")
    _skill_table(best)
    print(f"\nper 500 Hz step while standing ({best['qp_steps']} of {best['steps']} steps), µs: contact QP "
          f"{best['qp_us']:.1f}, Pinocchio {best['pinocchio_us']:.1f}")
    log_figure(args)


def _skill_table(best: dict) -> None:
    print(f"{'skill':<10} {'argument':<22} {'outcome':<9} {'sim s':>7} {'wall s':>7} {'× real time':>11}")
    for name, kwargs, reason, sim_s, wall_s in best["skills"]:
        arg = ", ".join(f"{k}={v}" for k, v in kwargs.items())
        print(f"{name:<10} {arg:<22} {reason:<9} {sim_s:7.2f} {wall_s:7.2f} {sim_s / wall_s:11.1f}")
    print(f"{'total':<43}{best['sim_s']:7.2f} {best['wall_s']:7.2f} {best['sim_s'] / best['wall_s']:11.1f}")


def log_figure(args: argparse.Namespace) -> None:
    if args.no_log_figure:
        return
    writers = ("process", "thread") if args.log_writer == "both" else (args.log_writer,)
    for one_cpu in ((True, False) if args.log_cpus == "both" else (args.log_cpus == "one",)):
        off, on = log_on_off(args.repeats, one_cpu=one_cpu, base=args.base, writers=writers,
                             joint_state_hz=args.joint_state_hz)
        cpus = "one CPU" if one_cpu else f"{len(os.sched_getaffinity(0))} CPUs"
        print(f"\nthrough a RobotSession (robot thread, telemetry observers; joint states at "
              f"{args.joint_state_hz:g} Hz), {cpus}, best of {args.repeats}:")
        print(f"  {'MCAP log':<16} {'sim s':>7} {'wall s':>7} {'× real time':>11} {'log MB':>7} {'share of wall':>13}")
        rows = [("off", off)] + [(f"on, {w} writer", r) for w, r in on.items()]
        for label, r in rows:
            share = "" if r is off else f"{(r['wall_s'] - off['wall_s']) / r['wall_s'] * 100:12.1f}%"
            print(f"  {label:<16} {r['sim_s']:7.2f} {r['wall_s']:7.2f} {r['sim_s'] / r['wall_s']:11.1f} "
                  f"{r['log_bytes'] / 1e6:7.2f} {share:>13}")
        for w, r in on.items():
            cpu_share = (r["best_cpu_s"] - off["best_cpu_s"]) / r["best_cpu_s"]
            pairs = ", ".join(f"{x * 100:.1f}" for x in r["paired_shares"])
            print(f"  MCAP logging share, {w} writer: {(r['wall_s'] - off['wall_s']) / r['wall_s'] * 100:.1f} % of "
                  f"the motion wall time (best of each), median of the paired runs {r['median_share'] * 100:.1f} % "
                  f"({pairs}); {cpu_share * 100:.1f} % of this process's CPU time (best: off "
                  f"{off['best_cpu_s']:.2f} s, on {r['best_cpu_s']:.2f} s); dropped items: {r['dropped']}")


if __name__ == "__main__":
    main()
