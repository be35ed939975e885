"""The evaluation on Ray: real server subprocesses on one local Ray shared by the module's tests.

Three single-primitive SayCan tasks run on one worker and on two; every episode's record (but its wall times) and
trace, and every metric, must be the same. Then a worker's process is killed while its episode is in flight (as
soon as its server's log opens): Ray restarts it and reruns the episode, which comes out as it did undisturbed.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from ctm_mcp.evaluation.metrics import summarize
from ctm_mcp.evaluation.runner import RunConfig, RunResult, run
from ctm_mcp.evaluation.tasks import get_task
from process_tree import cmdline, descendants

TASKS = (97, 87, 88)   # NL Single Primitive, one motion each: move_to table; grasp coke (two phrasings)


def _run(tmp: Path, workers: int, task_ids: tuple[int, ...] = TASKS) -> RunResult:
    return run(RunConfig(planner="oracle", gate="off", tasks=tuple(get_task(t) for t in task_ids), seed=0,
                         workers=workers, server_log_dir=tmp))


def _comparable(result: RunResult) -> list[dict[str, Any]]:
    """Each episode's record without its wall times, and its trace."""
    out = []
    for r in result.results:
        record = r.record.model_dump(mode="json", exclude={"wall_time_s"})
        for call in record["calls"]:
            call.pop("wall_time_s", None)
        out.append({"record": record, "trace": r.trace})
    return out


@pytest.fixture(scope="module")
def one_worker(local_ray: Any, tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    return _run(tmp_path_factory.mktemp("ray-1"), 1)


def test_two_workers_give_the_one_worker_results(local_ray: Any, one_worker: RunResult,
                                                  tmp_path_factory: pytest.TempPathFactory) -> None:
    logs = tmp_path_factory.mktemp("ray-2")
    two = _run(logs, 2)
    assert one_worker.workers == 1 and two.workers == 2
    assert [r.record.task_id for r in two.results] == list(TASKS)          # sorted by (epoch, task), not arrival
    assert _comparable(two) == _comparable(one_worker)
    assert summarize(two.episodes, n_resamples=200) == summarize(one_worker.episodes, n_resamples=200)
    assert one_worker.server_restarts == two.server_restarts == 0
    assert not two.setup_errors and not two.worker_deaths
    # both workers ran episodes, each on its own server subprocess with its own session log
    assert sorted(p.parent.name for p in logs.glob("worker-*/session-*.mcap")) == ["worker-0", "worker-1"]


def test_a_worker_killed_mid_episode_is_restarted_and_the_episode_rerun(local_ray: Any, one_worker: RunResult,
                                                                        tmp_path: Path) -> None:
    killed: dict[str, int] = {}

    def killer() -> None:
        # the actor of this run, once its server subprocess is up and the episode is under way
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            for pid in descendants(os.getpid()):
                if cmdline(pid).startswith("ray::EpisodeWorker"):
                    servers = [c for c in descendants(pid) if "ctm_mcp.server.cli" in cmdline(c)]
                    if servers and list(tmp_path.glob("worker-0/session-*.mcap")):
                        # at once: the episode is a single short motion, done within a second of the log opening
                        os.kill(pid, signal.SIGKILL)
                        killed.update(actor=pid, server=servers[0])
                        return
            time.sleep(0.2)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    result = _run(tmp_path, 1, TASKS[:1])
    thread.join(timeout=5)
    assert killed, "no worker was found to kill"
    # Ray restarted the actor and ran the episode again: the same record as the undisturbed run, nothing dropped
    assert not result.worker_deaths and len(result.results) == 1
    assert _comparable(result) == _comparable(one_worker)[:1]
    assert len(list(tmp_path.glob("worker-0/session-*.mcap"))) == 2       # a second server, from the restart
    # the dead actor's server saw its stdin close and exited
    deadline = time.monotonic() + 30
    while Path(f"/proc/{killed['server']}").exists() and "ctm_mcp.server.cli" in cmdline(killed["server"]):
        assert time.monotonic() < deadline, "the killed worker's server subprocess is still running"
        time.sleep(0.5)
