"""What a run leaves behind: the episodes as JSON, a markdown report of the metrics per family, and back again.

``episodes.json``::

    {"run": {planner, gate, epochs, seed, workers, tasks, wall_time_s, server_restarts, ...},
     "episodes": [{"record": <EpisodeRecord>, "trace": {...}}, ...]}

``report.md``: one table per (planner, gate) group, a row per family and one for all tasks, every metric of
:mod:`ctm_mcp.evaluation.metrics` with its 95% interval and what it was computed over; then the failed calls by
tool and reason, and the tasks whose goal did not hold, with the first failing call's message.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .episode import EpisodeResult
from .metrics import Estimate, StepCheckSummary, group_episodes, jsonable, summarize
from .records import EpisodeRecord
from .saycan import FAMILY_NAMES
from .tasks import EvalTask, load_eval_tasks

EPISODES_FILE = "episodes.json"
REPORT_FILE = "report.md"
ALL = "all"

#: (column header, summary key) of the main table, in order.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("TSR", "TSR"), ("ESR", "ESR"), ("refused", "refusal_rate"), ("infeasible", "infeasible_rate"), ("AEL", "AEL"),
    ("PSA AUROC", "PSA_AUROC"), ("PSA ECE", "PSA_ECE"), ("TE", "TE"), ("unsafe/100", "unsafe_per_100_calls"),
)


def write_episodes(path: Path, meta: Mapping[str, Any], results: Sequence[EpisodeResult]) -> None:
    """The run's episodes (records and traces) as one JSON file."""
    payload = {"run": jsonable(dict(meta)),
               "episodes": [{"record": r.record.model_dump(mode="json"), "trace": jsonable(r.trace)}
                            for r in results]}
    path.write_text(json.dumps(payload, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


def load_episodes(path: Path) -> tuple[dict[str, Any], list[EpisodeRecord], list[dict[str, Any]]]:
    """(run metadata, records, traces) of an ``episodes.json``."""
    payload = json.loads(Path(path).read_text(encoding="utf-8"))
    records = [EpisodeRecord.model_validate(e["record"]) for e in payload["episodes"]]
    return payload.get("run", {}), records, [e.get("trace", {}) for e in payload["episodes"]]


def _fmt(est: Estimate, digits: int = 3) -> str:
    if est.n == 0 or math.isnan(est.value):
        return "–"
    if math.isnan(est.low):
        return f"{est.value:.{digits}f}"
    return f"{est.value:.{digits}f} [{est.low:.{digits}f}, {est.high:.{digits}f}]"


def _fmt_steps(s: StepCheckSummary) -> str:
    if s.motion_steps == 0:
        return "–"
    return (f"{100 * s.valid_fraction:.0f}% valid, {100 * s.progress_fraction:.0f}% progress, "
            f"{s.mismatches} mismatch")


def family_summaries(episodes: Sequence[EpisodeRecord], tasks: Mapping[int, EvalTask], n_resamples: int = 2000
                     ) -> dict[str, dict[str, object]]:
    """``summarize`` per family present (in the paper's order), and over all of them (``"all"``)."""
    by_family = group_episodes(episodes, ("family",))
    out: dict[str, dict[str, object]] = {}
    for family in FAMILY_NAMES:
        if (family,) in by_family:
            out[family] = summarize(by_family[(family,)], tasks, n_resamples=n_resamples)
    out[ALL] = summarize(list(episodes), tasks, n_resamples=n_resamples)
    return out


def metrics_table(summaries: Mapping[str, Mapping[str, object]]) -> str:
    """The markdown table: a row per family (and all), a column per metric with its 95% interval."""
    head = ["family", "episodes", *[c for c, _ in COLUMNS], "calls", "step check"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for family, s in summaries.items():
        esr: Estimate = s["ESR"]  # type: ignore[assignment]
        cells = [f"**{family}**" if family == ALL else family, str(s["episodes"])]
        cells += [_fmt(s[key]) for _, key in COLUMNS]  # type: ignore[arg-type]
        cells += [str(esr.n), _fmt_steps(s["step_check"])]  # type: ignore[arg-type]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def failure_table(episodes: Sequence[EpisodeRecord]) -> str:
    """Calls that did not succeed, by tool, error kind and reason."""
    counts = Counter((c.tool, c.error_kind, c.outcome_reason) for e in episodes for c in e.calls if c.is_error)
    issued = Counter(c.tool for e in episodes for c in e.calls)
    if not counts:
        return "No call failed."
    lines = ["| tool | error kind | reason | calls | of the tool's calls |", "|---|---|---|---|---|"]
    for (tool, kind, reason), n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        lines.append(f"| {tool} | {kind} | {reason} | {n} | {n}/{issued[tool]} |")
    return "\n".join(lines)


def unsolved_list(results: Sequence[EpisodeResult]) -> str:
    """Each episode whose goal did not hold: the task, the goal, and its failed calls with their messages."""
    rows = []
    for r in results:
        if r.record.goal_satisfied:
            continue
        messages = r.trace.get("error_messages") or [None] * len(r.record.calls)
        failed = [f"`{c.tool} {_args(c.arguments)}` → {c.error_kind}/{c.outcome_reason}"
                  + (f": {m}" if m else "")
                  for c, m in zip(r.record.calls, messages) if c.is_error]
        why = "; ".join(failed) if failed else "every call succeeded; the goal check did not hold"
        if r.trace.get("server_died"):
            why = f"server died: {r.trace['server_died']}"
        rows.append(f"- task {r.record.task_id} (epoch {r.record.epoch}, {r.record.family}) "
                    f"`{r.trace.get('goal', '')}`: {why}")
    return "\n".join(rows) if rows else "Every episode's goal held."


def _args(arguments: Mapping[str, Any]) -> str:
    return " ".join(str(v) if k in ("target", "object", "location") else f"{k}={v}" for k, v in arguments.items())


def render_report(meta: Mapping[str, Any], results: Sequence[EpisodeResult],
                  tasks: Mapping[int, EvalTask] | None = None, n_resamples: int = 2000,
                  command: str | None = None, plot_file: str | None = None) -> tuple[str, dict[str, Any]]:
    """The markdown report and the summaries it shows (JSON-able)."""
    tasks = tasks if tasks is not None else {t.id: t for t in load_eval_tasks()}
    episodes = [r.record for r in results]
    parts = [f"# SayCan evaluation: planner `{meta.get('planner')}`, gate `{meta.get('gate')}`", ""]
    if command:
        parts += [f"Command: `{command}`", ""]
    parts += [f"{len(episodes)} episodes ({len({e.task_id for e in episodes})} tasks × {meta.get('epochs')} epochs, "
              f"seed {meta.get('seed')}), {meta.get('workers')} server process(es), wall time "
              f"{meta.get('wall_time_s', 0):.1f} s, server restarts {meta.get('server_restarts', 0)}. Every number "
              "below is computed from these episodes, run in the simulation through MCP.", ""]
    summaries_json: dict[str, Any] = {}
    groups = group_episodes(episodes, ("planner", "gate_mode"))
    for (planner, gate), group in groups.items():
        summaries = family_summaries(group, tasks, n_resamples)
        summaries_json[f"{planner}/{gate}"] = jsonable(summaries)
        parts += [f"## {planner}, gate {gate}", "", metrics_table(summaries), ""]
    parts += [
        "95% intervals, over tasks (never over calls, nor over the epochs of one task): Wilson for TSR with one "
        "episode per task (a bootstrap over tasks with more), Student's t over the tasks' means for AEL and TE "
        "(TE's clipped to [0, 1]), a bootstrap over tasks for the call-level rates, AUROC and ECE. `calls`: the "
        "calls the rates are over. `refused`: refused by the gate; `infeasible`: refused by the robot's precondition "
        "checks (hand full or empty, not at the location, out of reach, ...), which never reach the gate. PSA needs "
        "gate verdicts (`--gate shadow` gives one on every executed motion); `–` where there are none. Step check: "
        "motion calls valid in the symbolic world when issued / that would shorten the shortest plan to the goal / "
        "executed calls the symbolic world calls impossible (see `metrics.check_steps` for what it does not "
        "measure).", "",
        "## Failed calls", "", failure_table(episodes), "",
        "## Episodes whose goal did not hold", "", unsolved_list(results), "",
    ]
    if plot_file:
        parts += [f"![metrics over epochs]({plot_file})", ""]
    if meta.get("setup_errors"):
        parts += ["## Episodes that could not be set up", ""] + [f"- {e}" for e in meta["setup_errors"]] + [""]
    return "\n".join(parts), summaries_json


__all__ = ["write_episodes", "load_episodes", "render_report", "metrics_table", "failure_table", "unsolved_list",
           "family_summaries", "EPISODES_FILE", "REPORT_FILE", "COLUMNS"]
