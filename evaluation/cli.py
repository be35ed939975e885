"""``ctm-mcp-eval``: run the SayCan tasks through the MCP server and report honest metrics.

    ctm-mcp-eval --planner oracle --gate off --epochs 1                        # all 101 tasks, the gold plans
    ctm-mcp-eval --planner saycan --gate shadow --epochs 9 --seed 0 --family "NL Nouns"
    ctm-mcp-eval --planner random --gate on --tasks 2,9,97 --workers 1 --out results/random-on
    ctm-mcp-eval --planner oracle --gate on --epochs 9 --ray-address HEAD:6379  # across a Ray cluster
    ctm-mcp-eval --suite hazards --scenes 30 --calls 12 --out docs/eval        # the gate on held-out hazard worlds

``--suite saycan`` (the default) runs the 101 SayCan tasks as below; ``--suite hazards`` runs the hazard suite
instead (:mod:`ctm_mcp.evaluation.hazards`, its own options: ``ctm-mcp-eval --suite hazards --help``).

The episodes run on Ray: locally one worker (one server process) per core, ``--workers N`` at most, or across the
cluster ``--ray-address`` joins (see the README). The records do not depend on the number of workers.

Writes into ``--out`` (default ``eval-runs/<planner>-gate-<gate>-<time>``): ``episodes.json`` (every episode's
record and trace), ``report.md`` (a table per family with 95% intervals, the failed calls, the unsolved tasks),
``metrics_by_epoch.png`` (the metrics over epochs, as the paper's figure 5 lays them out), ``summary.json`` (the
tables' numbers), and ``server-logs/`` (each server process's MCAP session log and stderr; ``--server-log-dir``
puts them elsewhere). Prints where they went
and the wall time. Exit status 0 when the run completed (whatever the metrics), 1 when it could not run, 2 for bad
usage.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from .report import EPISODES_FILE, REPORT_FILE, render_report, write_episodes
from .runner import GATE_MODES, PLANNERS, RunConfig, estimate_wall_time_s, run, select_tasks
from .tasks import load_eval_tasks

PROG = "ctm-mcp-eval"
SUITES = ("saycan", "hazards")
PLOT_FILE = "metrics_by_epoch.png"
SUMMARY_FILE = "summary.json"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Run the 101 SayCan tasks through ctm-mcp-server (MCP over "
                                "stdio) with a planner, and report TSR, ESR, refusal rate, AEL, PSA, TE, unsafe calls "
                                "and the step check with 95% intervals.")
    p.add_argument("--suite", choices=SUITES, default="saycan",
                   help="saycan: the 101 SayCan tasks (these options); hazards: the gate on held-out hazard worlds "
                   "(see --suite hazards --help)")
    p.add_argument("--planner", choices=PLANNERS, required=True,
                   help="oracle: the gold plans; saycan: say (language) x can (gate affordance); random: a floor")
    p.add_argument("--gate", choices=GATE_MODES, default="off",
                   help="the server's gate: off, on (refuse calls predicted to fail), shadow (predict, never refuse)")
    p.add_argument("--epochs", type=int, default=1, help="repetitions; epoch e resets each scene with seed S+e")
    p.add_argument("--seed", type=int, default=0, help="the scene seed of epoch 0 (and of the planners' RNG)")
    p.add_argument("--family", default=None, help="only this family (e.g. 'NL Nouns', 'Long-Horizon')")
    p.add_argument("--tasks", default=None, metavar="FILE_OR_IDS",
                   help="only these task ids: '2,9,97', '1-15', or a file with ids (commas, spaces or lines)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default eval-runs/<name>-<time>)")
    p.add_argument("--workers", type=int, default=None,
                   help="Ray workers (each one server process) at once; default one per CPU of the Ray cluster "
                   "(locally: one per core)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="join this Ray cluster (e.g. HEAD:6379, after `ray start --head`) instead of starting Ray "
                   "on this machine")
    p.add_argument("--base", choices=("planar", "floating"), default="planar",
                   help="the robot's body the server runs (ctm-mcp-server --base): planar (default) or floating")
    p.add_argument("--affordance", choices=("auto", "gate", "symbolic"), default="auto",
                   help="saycan only: the 'can' (auto: the gate's assess when the server has a gate, else symbolic)")
    p.add_argument("--server-log-dir", type=Path, default=None, metavar="DIR",
                   help="where the servers write their MCAP session logs and stderr (default OUT/server-logs; "
                   "about 9 MB per episode)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples of the intervals")
    p.add_argument("--server-arg", action="append", default=[], metavar="ARG",
                   help="an extra flag for ctm-mcp-server (repeatable), e.g. --server-arg=--gate-deadline-ms=300")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_task_ids(text: str) -> list[int]:
    """'2,9,97', '1-15', '3 5 7', or a path to a file holding such text ('#' starts a comment)."""
    path = Path(text)
    if path.is_file():
        text = path.read_text(encoding="utf-8")
    ids: list[int] = []
    text = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    for token in text.replace(",", " ").split():
        if "-" in token:
            a, _, b = token.partition("-")
            ids.extend(range(int(a), int(b) + 1))
        else:
            ids.append(int(token))
    if not ids:
        raise ValueError(f"no task ids in {text!r}")
    return ids


def _duration(seconds: float) -> str:
    seconds = float(seconds)
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"


def _suite(argv: Sequence[str]) -> tuple[str, list[str]]:
    """The ``--suite`` named in ``argv`` and the other arguments."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--suite", choices=SUITES, default="saycan")
    known, rest = pre.parse_known_args(argv)
    return known.suite, rest


def main(argv: Sequence[str] | None = None) -> int:
    given = list(sys.argv[1:] if argv is None else argv)
    suite, rest = _suite(given)
    if suite == "hazards":
        from .hazards import main as hazards_main

        return hazards_main(rest, prog=f"{PROG} --suite hazards")
    parser = build_parser()
    args = parser.parse_args(given)
    if args.epochs < 1 or (args.workers is not None and args.workers < 1):
        parser.error("--epochs and --workers must be at least 1")
    try:
        ids = parse_task_ids(args.tasks) if args.tasks else None
        tasks = select_tasks(load_eval_tasks(), args.family, ids)
    except ValueError as exc:
        parser.error(str(exc))
    if not tasks:
        parser.error("no task matches --family / --tasks")
    stamp = time.strftime("%Y%m%dT%H%M%S")
    body = "" if args.base == "planar" else f"-{args.base}"
    out: Path = args.out or Path("eval-runs") / f"{args.planner}{body}-gate-{args.gate}-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    config = RunConfig(planner=args.planner, gate=args.gate, tasks=tasks, epochs=args.epochs, seed=args.seed,
                       workers=args.workers, server_log_dir=args.server_log_dir or out / "server-logs",
                       affordance=args.affordance, ray_address=args.ray_address,
                       server_args=(*(("--base", args.base) if args.base != "planar" else ()), *args.server_arg))
    command = " ".join([PROG, *map(shlex.quote, sys.argv[1:] if argv is None else argv)])
    print(f"{PROG}: {len(tasks)} tasks × {args.epochs} epochs, planner {args.planner}, gate {args.gate}, "
          f"{args.base} body, "
          f"{f'{args.workers} worker(s)' if args.workers else 'a worker per CPU'} on Ray"
          f"{' at ' + args.ray_address if args.ray_address else ''} -> {out}", file=sys.stderr, flush=True)
    try:
        result = run(config, progress=not args.no_progress)
    except Exception as exc:   # the servers could not start, the embedder is missing, ...
        print(f"{PROG}: error: {type(exc).__name__}: {' '.join(str(exc).split())[:2000]}", file=sys.stderr)
        return 1
    meta = {**result.meta(), "command": command}
    write_episodes(out / EPISODES_FILE, meta, result.results)
    report, summaries = render_report(meta, result.results, n_resamples=args.resamples, command=command,
                                      plot_file=PLOT_FILE)
    (out / REPORT_FILE).write_text(report, encoding="utf-8")
    (out / SUMMARY_FILE).write_text(json.dumps({"run": meta, "summaries": summaries}, indent=1) + "\n",
                                    encoding="utf-8")
    from .plot import plot_epochs

    gold = {t.id: t.gold_length for t in load_eval_tasks()}
    plot_epochs(result.episodes, gold, out / PLOT_FILE,
                title=f"{args.planner}, gate {args.gate}: metrics over epochs ({len(result.episodes)} episodes)",
                n_resamples=min(args.resamples, 500))
    solved = sum(e.goal_satisfied for e in result.episodes)
    full = estimate_wall_time_s(result, 101 * 9)
    print(f"{PROG}: {len(result.episodes)} episodes, goal held in {solved}; wall time {_duration(result.wall_time_s)} "
          f"({result.server_restarts} server restarts); 101 × 9 episodes at this rate: about {_duration(full)} with "
          f"{result.workers} worker(s)")
    for path in (*(out / name for name in (EPISODES_FILE, REPORT_FILE, PLOT_FILE, SUMMARY_FILE)),
                 config.server_log_dir):
        print(f"  {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
