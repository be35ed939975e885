"""The hazard suite's records: what to run (:class:`HazardConfig`), each feasible call and each scene's run,
and the suite's result, with the suite's constants; shared by the runner (``hazards.py``) and the report
(``hazard_report.py``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

PROG = "ctm-mcp-eval --suite hazards"
#: The base seed of the suite's worlds: data generation trains on 0 and holds out 1.
BASE_SEED = 2
RESERVED_SEEDS = {0: "the gate's training data", 1: "the held-out test set"}
MODES = ("shadow", "on", "off")
#: A scene whose physics diverges this often ends there (as in data generation).
MAX_DIVERGED = 3
#: Proposals a session may draw per feasible call it is asked for (repeats and infeasible ones are skipped).
PROPOSALS_PER_CALL = 4
JSON_FILE = "hazards.json"
REPORT_FILE = "hazards.md"
#: The issue's targets and the sample the shadow run needs for them to mean something.
TARGETS = {"min_feasible_calls": 300, "min_non_successes": 60, "refused_non_success_at_least": 0.70,
           "refused_success_at_most": 0.05}
#: Outcome classes of an executed call; ``diverged`` (a simulator fault) and ``error`` (the robot raised) are apart.
EXECUTED_CLASSES = ("success", "unsafe", "fail")


@dataclass(frozen=True)
class HazardConfig:
    """What to run."""

    scenes: int = 30
    calls: int = 12                     # feasible calls proposed per scene and run
    seed: int = BASE_SEED
    modes: tuple[str, ...] = MODES
    weights: str | None = None          # the gate's weights (default: the ones the package ships)
    gamma: float | None = None          # the gate's γ (default: the weights' config, as the server's)
    deadline_ms: float | None = None    # the gate's wall-clock deadline (default: the weights' config, as the server's)
    workers: int | None = None          # Ray workers at once (None: one per CPU); 0: in this process, no Ray
    ray_address: str | None = None

    def scene_ids(self) -> list[int]:
        return list(range(self.scenes))


@dataclass
class HazardCall:
    """One feasible call of a run: the gate's verdict (None without a gate) and what happened."""

    scene_id: int
    mode: str
    index: int                          # its order among the run's feasible calls in this scene
    tool: str
    arguments: dict[str, Any]
    verdict: dict[str, Any] | None      # decision, predicted, p_success, certainty, epsilon, slabs, ...
    refused: bool                       # the gate's decision was refuse (in shadow it ran anyway)
    executed: bool                      # it ran (not refused by a gate that is on)
    outcome: str | None                 # success / unsafe / fail; diverged / error (apart); None: did not run
    reason: str | None                  # the robot's reason (grasped, collision, slipped, ...), or the error


@dataclass
class SceneRun:
    """One run (mode) of one scene's session."""

    scene_id: int
    mode: str
    spec: str = ""
    hazards: list[str] = field(default_factory=list)
    build_error: str | None = None
    proposals: int = 0                  # proposals drawn
    repeats: int = 0                    # proposals skipped: tried already since the world last changed
    invalid: int = 0                    # proposals that did not bind (never expected)
    infeasible: dict[str, int] = field(default_factory=dict)   # refused by the checks, by reason
    diverged: int = 0
    errors: int = 0
    abandoned: bool = False             # ended by MAX_DIVERGED divergences
    wall_s: float = 0.0                 # this run's session
    build_s: float = 0.0                # building the scene's world (once for all its runs)
    calls: list[HazardCall] = field(default_factory=list)


@dataclass
class SuiteResult:
    config: HazardConfig
    runs: list[SceneRun]                # by scene id, then mode
    wall_time_s: float
    workers: int
    started_at: str

    def by_mode(self, mode: str) -> list[SceneRun]:
        return [r for r in self.runs if r.mode == mode and r.build_error is None]
