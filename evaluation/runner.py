"""A run: a planner under one gate mode over a set of tasks and epochs, on K server processes in parallel.

Each worker owns one :class:`~ctm_mcp.evaluation.session.EvalServer` for the whole run and takes episodes (task,
epoch) from a shared queue, in epoch-major order; ``reset_scene`` separates them. When a server dies mid-episode
it is restarted and the episode is run again from its reset, once; if it dies again the episode is kept as a
failure whose last call is marked ``server_died`` (so nothing silently disappears from the denominators). An
episode whose scene cannot be built is an error of the run, not of the planner: it is reported and left out.

Everything an episode did is in its :class:`~ctm_mcp.evaluation.records.EpisodeRecord` and trace; the run adds
when, how long, and on what.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio

from .episode import EpisodeResult, EpisodeSetupError, Planner, run_episode
from .oracle import OraclePlanner
from .random_planner import RandomPlanner
from .records import CallRecord, EpisodeRecord
from .session import EvalServer, ServerDied
from .tasks import EvalTask

PLANNERS = ("oracle", "saycan", "random")
GATE_MODES = ("on", "off", "shadow")


def make_planner(name: str, **options: Any) -> Planner:
    """The planner called ``name`` (``oracle``, ``saycan``, ``random``)."""
    if name == "oracle":
        return OraclePlanner()
    if name == "random":
        return RandomPlanner()
    if name == "saycan":
        from .saycan_planner import SayCanPlanner

        return SayCanPlanner(affordance=options.get("affordance", "auto"))
    raise ValueError(f"unknown planner {name!r}; planners: {', '.join(PLANNERS)}")


@dataclass(frozen=True)
class RunConfig:
    """What to run."""

    planner: str
    gate: str
    tasks: tuple[EvalTask, ...]
    epochs: int = 1
    seed: int = 0
    workers: int = 1
    server_log_dir: Path = Path("runs")
    affordance: str = "auto"            # the SayCan planner's affordance: auto (gate if any) | gate | symbolic
    server_args: tuple[str, ...] = ()   # extra flags for ctm-mcp-server

    def episodes(self) -> list[tuple[int, EvalTask]]:
        """(epoch, task) of every episode, epoch-major."""
        return [(epoch, task) for epoch in range(self.epochs) for task in self.tasks]


@dataclass
class RunResult:
    """The episodes of a run, in (epoch, task) order, and what the run itself saw."""

    config: RunConfig
    results: list[EpisodeResult]
    wall_time_s: float
    server_restarts: int
    setup_errors: list[str] = field(default_factory=list)
    started_at: str = ""

    @property
    def episodes(self) -> list[EpisodeRecord]:
        return [r.record for r in self.results]

    def meta(self) -> dict[str, Any]:
        c = self.config
        return {
            "planner": c.planner, "gate": c.gate, "epochs": c.epochs, "seed": c.seed, "workers": c.workers,
            "tasks": [t.id for t in c.tasks], "affordance": c.affordance if c.planner == "saycan" else None,
            "server_args": list(c.server_args), "server_log_dir": str(c.server_log_dir),
            "episodes": len(self.results), "wall_time_s": round(self.wall_time_s, 2),
            "server_restarts": self.server_restarts, "setup_errors": self.setup_errors,
            "started_at": self.started_at, "machine": platform.node(), "python": platform.python_version(),
        }


def _died_record(task: EvalTask, planner: str, gate: str, epoch: int, seed: int, why: str) -> EpisodeResult:
    call = CallRecord(tool="server", is_error=True, error_kind="failed", outcome_reason="server_died")
    record = EpisodeRecord(task_id=task.id, family=task.family, planner=planner, gate_mode=gate, epoch=epoch,
                           seed=seed + epoch, calls=[call], goal_satisfied=False)
    return EpisodeResult(record, {"task_id": task.id, "epoch": epoch, "server_died": why})


async def run_async(config: RunConfig, on_episode: Callable[[EpisodeResult], None] | None = None) -> RunResult:
    """Run every episode of ``config`` (see the module docstring)."""
    planner = make_planner(config.planner, affordance=config.affordance)
    if config.planner == "saycan":
        await anyio.to_thread.run_sync(lambda: planner.scorer)   # load the embedder once, before the servers
    work = config.episodes()
    results: dict[int, EpisodeResult] = {}
    setup_errors: list[str] = []
    restarts = 0
    next_index = 0
    t0 = time.perf_counter()
    started_at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    async def worker(k: int) -> None:
        nonlocal next_index, restarts
        server = EvalServer(gate=config.gate, log_dir=config.server_log_dir / f"worker-{k}",
                            stderr_path=config.server_log_dir / f"worker-{k}.stderr", extra_args=config.server_args)
        await server.start()
        try:
            while next_index < len(work):
                index = next_index
                next_index += 1
                epoch, task = work[index]
                result = None
                for attempt in range(2):
                    try:
                        result = await run_episode(server, planner, task, epoch=epoch, seed=config.seed,
                                                   gate_mode=config.gate)
                        break
                    except EpisodeSetupError as exc:
                        setup_errors.append(str(exc))
                        break
                    except ServerDied as exc:
                        why = str(exc)
                        restarts += 1
                        await server.restart()
                        if attempt == 1:
                            result = _died_record(task, config.planner, config.gate, epoch, config.seed, why)
                if result is not None:
                    results[index] = result
                    if on_episode is not None:
                        on_episode(result)
        finally:
            await server.close()

    n_workers = max(1, min(config.workers, len(work)))
    async with anyio.create_task_group() as tg:
        for k in range(n_workers):
            tg.start_soon(worker, k)
    ordered = [results[i] for i in sorted(results)]
    return RunResult(config, ordered, time.perf_counter() - t0, restarts, setup_errors, started_at)


def run(config: RunConfig, progress: bool = False) -> RunResult:
    """:func:`run_async` from synchronous code, with a tqdm progress bar when ``progress``."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(config.episodes()), unit="ep", desc=f"{config.planner}/gate {config.gate}",
                   dynamic_ncols=True)
    solved = 0

    def tick(result: EpisodeResult) -> None:
        nonlocal solved
        solved += result.record.goal_satisfied
        if bar is not None:
            bar.update(1)
            bar.set_postfix(TSR=f"{solved / max(bar.n, 1):.2f}", refresh=False)

    try:
        return anyio.run(run_async, config, tick)
    finally:
        if bar is not None:
            bar.close()


def select_tasks(all_tasks: Sequence[EvalTask], family: str | None = None,
                 ids: Sequence[int] | None = None) -> tuple[EvalTask, ...]:
    """The tasks of ``family`` (a paper family name, case-insensitive) and/or with the given ids, in id order."""
    chosen = list(all_tasks)
    if ids is not None:
        wanted = set(ids)
        unknown = wanted - {t.id for t in all_tasks}
        if unknown:
            raise ValueError(f"no such task ids: {sorted(unknown)} (ids are 1..{len(all_tasks)})")
        chosen = [t for t in chosen if t.id in wanted]
    if family is not None:
        families = {t.family.lower(): t.family for t in all_tasks}
        if family.lower() not in families:
            raise ValueError(f"no family {family!r}; families: {', '.join(dict.fromkeys(t.family for t in all_tasks))}")
        chosen = [t for t in chosen if t.family == families[family.lower()]]
    return tuple(chosen)


def estimate_wall_time_s(result: RunResult, episodes: int, workers: int | None = None) -> float:
    """The wall time ``episodes`` episodes would take at this run's rate (per episode, per worker)."""
    n = len(result.results)
    if n == 0:
        return math.nan
    w = workers or result.config.workers
    return result.wall_time_s * (episodes / n) * (min(result.config.workers, n) / max(w, 1))


__all__ = ["RunConfig", "RunResult", "run", "run_async", "make_planner", "select_tasks", "estimate_wall_time_s",
           "PLANNERS", "GATE_MODES"]
