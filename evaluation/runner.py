"""A run: a planner under one gate mode over a set of tasks and epochs, on Ray workers in parallel.

The episodes (task, epoch) are handed out in epoch-major order to Ray actors (:mod:`ctm_mcp.cluster`): one per CPU
of the cluster (locally one per core; ``workers`` caps it), however many that is, 1 included. Each actor
(:class:`EpisodeWorker`) owns one :class:`~ctm_mcp.evaluation.session.EvalServer` subprocess for all the episodes it
is handed; ``reset_scene`` separates them. An episode is a function of (seed, epoch, task) alone (scene seed
``seed + epoch``, planner RNG from seed, task id and epoch), never of the actor that ran it or of the order, and the
results come back sorted by (epoch, task), so the records are the same for any number of workers.

When a server dies mid-episode the actor restarts it and runs the episode again from its reset, once; if it dies
again the episode is kept as a failure whose last call is marked ``server_died`` (so nothing silently disappears
from the denominators). When the actor's own process dies, Ray restarts it and reruns the episode (up to
``MAX_RETRIES`` times); past that the episode is kept the same way, ``server_died`` with the reason, and a fresh
actor takes its place. An episode whose scene cannot be built is an error of the run, not of the planner: it is
reported and left out. Any other error in a worker stops the run.

Everything an episode did is in its :class:`~ctm_mcp.evaluation.records.EpisodeRecord` and trace; the run adds
when, how long, and on what.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import platform
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio

from ctm_mcp.schemas.vocabulary import GATE_MODES

from .episode import EpisodeResult, EpisodeSetupError, Planner, run_episode
from .oracle import OraclePlanner
from .random_planner import RandomPlanner
from .records import EpisodeCall, EpisodeRecord
from .session import EvalServer, ServerDied
from .tasks import EvalTask

PLANNERS = ("oracle", "saycan", "random")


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
    workers: int | None = None          # Ray workers at once; None: one per CPU of the cluster (locally, per core)
    server_log_dir: Path = Path("runs")
    affordance: str = "auto"            # the SayCan planner's affordance: auto (gate if any) | gate | symbolic
    server_args: tuple[str, ...] = ()   # extra flags for ctm-mcp-server
    ray_address: str | None = None      # a Ray cluster to join (HEAD:6379); None: the connected one, or a local one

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
    workers: int = 1                    # the Ray workers that ran at once
    worker_deaths: list[str] = field(default_factory=list)   # Ray worker processes that died for good

    @property
    def episodes(self) -> list[EpisodeRecord]:
        return [r.record for r in self.results]

    def meta(self) -> dict[str, Any]:
        c = self.config
        return {
            "planner": c.planner, "gate": c.gate, "epochs": c.epochs, "seed": c.seed, "workers": self.workers,
            "tasks": [t.id for t in c.tasks], "affordance": c.affordance if c.planner == "saycan" else None,
            "server_args": list(c.server_args), "server_log_dir": str(c.server_log_dir),
            "episodes": len(self.results), "wall_time_s": round(self.wall_time_s, 2),
            "server_restarts": self.server_restarts, "setup_errors": self.setup_errors,
            "worker_deaths": self.worker_deaths, "ray_address": c.ray_address,
            "started_at": self.started_at, "machine": platform.node(), "python": platform.python_version(),
        }


def _died_record(task: EvalTask, planner: str, gate: str, epoch: int, seed: int, why: str) -> EpisodeResult:
    call = EpisodeCall(tool="server", is_error=True, error_kind="failed", outcome_reason="server_died")
    record = EpisodeRecord(task_id=task.id, family=task.family, planner=planner, gate_mode=gate, epoch=epoch,
                           seed=seed + epoch, calls=[call], goal_satisfied=False)
    return EpisodeResult(record, {"task_id": task.id, "epoch": epoch, "server_died": why})


@dataclass
class EpisodeDone:
    """What an :class:`EpisodeWorker` sends back for one episode: its result, or why there is none."""

    index: int
    result: EpisodeResult | None
    setup_error: str | None
    server_restarts: int


class EpisodeWorker:
    """A Ray actor (async): one server subprocess for every episode it is handed, on its own event loop.

    The server and its MCP client live in one long-lived task of the actor's loop (their anyio scopes must be
    entered and left in the same task); :meth:`run` hands that task an episode and waits for it. The server starts
    with the first episode and is restarted when it dies (see the module docstring)."""

    def __init__(self, config: RunConfig, k: int, log_root: str) -> None:
        self.config = config
        self.k = k
        self.log_root = Path(log_root)
        self._queue: asyncio.Queue[tuple[int, asyncio.Future[EpisodeDone]] | None] | None = None
        self._owner: asyncio.Task[None] | None = None

    async def run(self, index: int) -> EpisodeDone:
        """Run episode ``index`` of ``config.episodes()``."""
        loop = asyncio.get_running_loop()
        if self._owner is None or self._owner.done():
            self._queue = asyncio.Queue()
            self._owner = loop.create_task(self._serve())
        assert self._queue is not None
        reply: asyncio.Future[EpisodeDone] = loop.create_future()
        self._queue.put_nowait((index, reply))
        await asyncio.wait({reply, self._owner}, return_when=asyncio.FIRST_COMPLETED)
        if reply.done():
            return reply.result()
        self._owner.result()               # the server task ended without answering: raise its error
        raise RuntimeError(f"worker {self.k}: the server task stopped")

    async def close(self) -> None:
        """Stop the server (the end of the run)."""
        if self._owner is not None and not self._owner.done() and self._queue is not None:
            self._queue.put_nowait(None)
            with contextlib.suppress(Exception):
                await self._owner

    async def _serve(self) -> None:
        config, k = self.config, self.k
        planner = make_planner(config.planner, affordance=config.affordance)
        if config.planner == "saycan":
            await anyio.to_thread.run_sync(lambda: planner.scorer)   # load the embedder before the server
        server = EvalServer(gate=config.gate, log_dir=self.log_root / f"worker-{k}",
                            stderr_path=self.log_root / f"worker-{k}.stderr", extra_args=config.server_args)
        assert self._queue is not None
        await server.start()
        try:
            while (item := await self._queue.get()) is not None:
                index, reply = item
                try:
                    done = await self._episode(server, planner, index)
                except Exception as exc:
                    reply.set_exception(exc)
                    raise
                reply.set_result(done)
        finally:
            await server.close()

    async def _episode(self, server: EvalServer, planner: Planner, index: int) -> EpisodeDone:
        config = self.config
        epoch, task = config.episodes()[index]
        restarts = 0
        for attempt in range(2):
            try:
                result = await run_episode(server, planner, task, epoch=epoch, seed=config.seed,
                                           gate_mode=config.gate)
                return EpisodeDone(index, result, None, restarts)
            except EpisodeSetupError as exc:
                return EpisodeDone(index, None, str(exc), restarts)
            except ServerDied as exc:
                why = str(exc)
                restarts += 1
                await server.restart()
                if attempt == 1:
                    return EpisodeDone(index, _died_record(task, config.planner, config.gate, epoch, config.seed,
                                                           why), None, restarts)
        raise AssertionError("unreachable")


def run_episodes(config: RunConfig, on_episode: Callable[[EpisodeResult], None] | None = None) -> RunResult:
    """Run every episode of ``config`` on Ray (see the module docstring); ``on_episode`` sees each result as it
    comes back."""
    import ray

    from ctm_mcp.cluster import MAX_RETRIES, ray_session, runtime_env, worker_count

    work = config.episodes()
    results: dict[int, EpisodeResult] = {}
    setup_errors: dict[int, str] = {}
    deaths: list[str] = []
    restarts = 0
    t0 = time.perf_counter()
    started_at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    log_root = str(Path(config.server_log_dir).resolve())   # the actors do not share the driver's working directory
    with ray_session(config.ray_address):
        n_workers = worker_count(config.workers, len(work))
        actor_class = ray.remote(EpisodeWorker).options(num_cpus=1, max_restarts=MAX_RETRIES,
                                                        max_task_retries=MAX_RETRIES, runtime_env=runtime_env())
        actors = {k: actor_class.remote(config, k, log_root) for k in range(n_workers)}
        todo = deque(range(len(work)))
        pending: dict[Any, tuple[int, int]] = {}

        def feed(k: int) -> None:
            if todo:
                index = todo.popleft()
                pending[actors[k].run.remote(index)] = (k, index)

        try:
            for k in actors:
                feed(k)
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                k, index = pending.pop(ref)
                try:
                    done: EpisodeDone = ray.get(ref)
                except ray.exceptions.RayActorError as exc:
                    # The actor's process died MAX_RETRIES + 1 times on this episode: on record, and a fresh actor.
                    epoch, task = work[index]
                    why = (f"the Ray worker running it died {MAX_RETRIES + 1} times: {type(exc).__name__}: "
                           f"{' '.join(str(exc).split())[:500]}")
                    deaths.append(f"task {task.id} epoch {epoch}: {why}")
                    print(f"warning: task {task.id}, epoch {epoch}: {why}", file=sys.stderr, flush=True)
                    if len(deaths) > n_workers + MAX_RETRIES:
                        raise RuntimeError(f"{len(deaths)} Ray workers died for good; the last: {why}") from exc
                    results[index] = _died_record(task, config.planner, config.gate, epoch, config.seed, why)
                    if todo:
                        actors[k] = actor_class.remote(config, k, log_root)
                    else:
                        del actors[k]
                    if on_episode is not None:
                        on_episode(results[index])
                else:
                    restarts += done.server_restarts
                    if done.setup_error is not None:
                        setup_errors[index] = done.setup_error
                    elif done.result is not None:
                        results[index] = done.result
                        if on_episode is not None:
                            on_episode(done.result)
                if k in actors:
                    feed(k)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            with contextlib.suppress(Exception):
                ray.get([a.close.remote() for a in actors.values()], timeout=60)
            for actor in actors.values():
                with contextlib.suppress(Exception):
                    ray.kill(actor)
    ordered = [results[i] for i in sorted(results)]
    return RunResult(config, ordered, time.perf_counter() - t0, restarts,
                     [setup_errors[i] for i in sorted(setup_errors)], started_at, n_workers, deaths)


def run(config: RunConfig, progress: bool = False) -> RunResult:
    """:func:`run_episodes`, with a tqdm progress bar (advanced as each episode comes back) when ``progress``."""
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
        return run_episodes(config, tick)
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
    w = workers or result.workers
    return result.wall_time_s * (episodes / n) * (min(result.workers, n) / max(w, 1))


__all__ = ["RunConfig", "RunResult", "EpisodeWorker", "EpisodeDone", "run", "run_episodes", "make_planner",
           "select_tasks", "estimate_wall_time_s", "PLANNERS", "GATE_MODES"]
