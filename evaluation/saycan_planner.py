"""The SayCan planner: say × can over the robot's skills, from the instruction text alone.

Each step (Ahn et al., 2022, "Do As I Can, Not As I Say", with our CTM as the value function):

1. **Candidates**: ``move_to`` each location ("go to the table"; the user: "bring it to you"), ``move_to`` each
   object not in a hand ("find a coke": the robot walks to the location holding it, as the reference plans'
   "find" steps do), ``grasp`` each object not in a hand ("pick up the coke"), ``place`` at each location from
   each hand that holds something ("put down the coke"), and ``done``.
2. **Say**: :class:`~ctm_mcp.evaluation.language.SayScorer` (retrieval over SayCan's reference plans for the kind
   of step, sentence embeddings of the instruction for its object or place), a distribution over the candidates.
3. **Can**: the affordance of :mod:`ctm_mcp.evaluation.affordance`: the gate's P(success) from ``assess`` when the
   server has a gate, else the symbolic preconditions (and the trace says so). ``done`` can always be done.
4. **Choose** ``argmax say × can`` and call it; stop at ``done`` or when the motion-call budget is spent
   (:func:`~ctm_mcp.evaluation.episode.step_budget`: twice the gold plan's length, at least 4; the planner is not
   told the gold plan, it is only cut off).

The argmax is found without asking the affordance of every candidate: candidates are visited in order of falling
say, and since can ≤ 1, once a candidate's say is no higher than the best say × can so far, none after it can win.
This gives exactly the argmax over all candidates, with a fraction of the ``assess`` calls (each one renders the
head camera).

What the planner knows: the instruction; the object names and kinds from one ``query_scene`` at the start (a step
of the episode, recorded); where the robot is and what it holds from each motion's report; where each object is,
from that first query and the grasps and places that succeeded since. Two rules beyond SayCan, both because an
embedder does not read the history the way SayCan's language model does:

* a call that failed or was refused is not issued again, identically, until some step has succeeded (the world it
  failed in has not changed, so it would only spend the budget);
* a step that would change nothing is not a candidate: a ``move_to`` to the location the robot stands at (or to
  an object there), a ``grasp`` of the object the last step put down, a ``place`` of the object the last step
  picked up, where it was picked up.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ctm_mcp.robot.catalog import LOCATIONS
from ctm_mcp.robot.tools import find_motion_tool
from ctm_mcp.schemas.vocabulary import EFFECT_PICK_UP, EFFECT_PUT_DOWN, TOOL_GRASP, TOOL_MOVE_TO, TOOL_PLACE

from .affordance import Affordance, AffordanceUnavailable, GateAffordance, SymbolicAffordance
from .episode import EpisodeContext
from .language import SayConfig, SayScorer, shared_encoder, skill_content, skill_text, step_type

DONE = ("done", ())

AFFORDANCE_MODES = ("auto", "gate", "symbolic")


def _key(tool: str, arguments: dict[str, Any]) -> tuple[str, tuple[tuple[str, Any], ...]]:
    return tool, tuple(sorted(arguments.items()))


def _undoes(candidate: tuple[str, dict[str, Any], str | None], last_ok: tuple[str, str | None] | None) -> bool:
    """Whether a candidate would undo the last successful step (grasp after place of the same object, place
    after grasp of the same object; the robot has not moved in between, or the last step would be a move)."""
    if last_ok is None:
        return False
    tool, args, held = candidate
    last_tool, last_object = last_ok
    effect, last_effect = _effect(tool), _effect(last_tool)
    if effect == EFFECT_PICK_UP and last_effect == EFFECT_PUT_DOWN:
        return args.get("object") == last_object
    if effect == EFFECT_PUT_DOWN and last_effect == EFFECT_PICK_UP:
        return held == last_object
    return False


def _effect(tool: str) -> str | None:
    """What a motion tool does to the world (None for ``done``)."""
    motion = find_motion_tool(tool)
    return None if motion is None else motion.effect


class SayCanPlanner:
    """say (language) × can (affordance), step by step, until ``done``."""

    name = "saycan"

    def __init__(self, affordance: str = "auto", scorer: SayScorer | None = None,
                 config: SayConfig | None = None) -> None:
        if affordance not in AFFORDANCE_MODES:
            raise ValueError(f"affordance must be one of {AFFORDANCE_MODES}, not {affordance!r}")
        self.affordance_mode = affordance
        self._scorer = scorer
        self._config = config

    @property
    def scorer(self) -> SayScorer:
        if self._scorer is None:
            self._scorer = SayScorer(shared_encoder(), config=self._config)
        return self._scorer

    def _affordance(self, ctx: EpisodeContext) -> tuple[Affordance, str | None]:
        if self.affordance_mode == "symbolic":
            return SymbolicAffordance(), "asked for (--affordance symbolic)"
        if "assess" not in ctx.tools:
            if self.affordance_mode == "gate":
                raise AffordanceUnavailable("the server has no 'assess' tool")
            return SymbolicAffordance(), "the server has no 'assess' tool"
        return GateAffordance(), None

    async def run(self, ctx: EpisodeContext) -> None:
        scorer = self.scorer
        scene = await ctx.call("query_scene", {})
        objects = [(str(o["name"]), str(o.get("kind") or o["name"])) for o in scene.content.get("objects", [])]
        kind_of = dict(objects)
        where = {str(o["name"]): o.get("location") for o in scene.content.get("objects", [])}
        robot = dict(scene.content.get("robot") or {})
        affordance, fallback_reason = self._affordance(ctx)
        retrieved = scorer.retrieve(ctx.instruction)
        steps: list[dict[str, Any]] = []
        ctx.notes.update({
            "affordance": affordance.source, "affordance_fallback": fallback_reason,
            "retrieved": [{"instruction": r.plan.instruction, "similarity": round(r.similarity, 4),
                           "weight": round(r.weight, 4)} for r in retrieved],
            "excluded_references": scorer.near_duplicates(ctx.instruction),
            "steps": steps, "ended": None,
        })
        done_steps = 0
        last_ok: tuple[str, str | None] | None = None     # (tool, object) of the last step that succeeded
        failed_since_success: set[tuple[str, tuple[tuple[str, Any], ...]]] = set()
        while ctx.motion_calls < ctx.budget:
            candidates = [c for c in self._candidates(objects, robot, where) if not _undoes(c, last_ok)]
            texts = [skill_text(tool, {**args, "held": held} if held else args, kind_of)
                     for tool, args, held in candidates]
            contents = [skill_content(tool, {**args, "held": held} if held else args, kind_of)
                        for tool, args, held in candidates]
            groups = [step_type(tool, args) for tool, args, _ in candidates]
            say = scorer.score(ctx.instruction, retrieved, done_steps, texts, contents, groups)
            try:
                await affordance.begin_step(ctx)
                choice, scored = await self._argmax(ctx, affordance, candidates, say.say, failed_since_success)
            except AffordanceUnavailable as exc:
                if affordance.source == "symbolic" or self.affordance_mode == "gate":
                    raise
                affordance = SymbolicAffordance()
                ctx.notes.update({"affordance": "symbolic", "affordance_fallback": str(exc)})
                await affordance.begin_step(ctx)
                choice, scored = await self._argmax(ctx, affordance, candidates, say.say, failed_since_success)
            tool, args, held_name = candidates[choice]
            steps.append({
                "step": len(steps), "done_steps": done_steps, "prior": list(say.prior_texts),
                "chosen": texts[choice], "tool": tool, "arguments": args, "affordance": affordance.source,
                "top": [{"text": texts[i], "tool": candidates[i][0], "arguments": candidates[i][1],
                         "say": round(float(say.say[i]), 4),
                         "can": None if c is None else round(c, 4),
                         "score": None if c is None else round(float(say.say[i]) * c, 4)}
                        for i, c in sorted(scored.items(), key=lambda kv: -say.say[kv[0]])[:6]],
            })
            if tool == "done":
                ctx.notes["ended"] = "done"
                self._note_sources(ctx, affordance)
                return
            outcome = await ctx.call(tool, args)
            if outcome.robot:
                robot = {**robot, **outcome.robot}
            if outcome.is_error:
                failed_since_success.add(_key(tool, args))
            else:
                done_steps += 1
                failed_since_success.clear()
                last_ok = (tool, None)
                effect = _effect(tool)
                if effect == EFFECT_PICK_UP:
                    where[args["object"]] = None
                    last_ok = (tool, args["object"])
                elif effect == EFFECT_PUT_DOWN:
                    placed = (outcome.motion or {}).get("details", {}).get("object") or held_name
                    if placed:
                        where[str(placed)] = args["location"]
                        last_ok = (tool, str(placed))
            steps[-1]["result"] = "ok" if not outcome.is_error else f"{outcome.error_kind}: {outcome.outcome_reason}"
            self._note_sources(ctx, affordance)
        ctx.notes["ended"] = "budget"

    @staticmethod
    def _note_sources(ctx: EpisodeContext, affordance: Affordance) -> None:
        """How the gate affordance's ``assess`` answers came: from the gate, or from the checks (infeasible)."""
        sources = getattr(affordance, "sources", None)
        if sources is not None:
            ctx.notes["assess_sources"] = dict(sources)

    @staticmethod
    def _candidates(objects: list[tuple[str, str]], robot: dict[str, Any], where: dict[str, str | None]
                    ) -> list[tuple[str, dict[str, Any], str | None]]:
        """(tool, arguments, held object for the text) of every candidate skill, ``done`` last."""
        holding = {h: n for h, n in (robot.get("holding") or {}).items() if n}
        held = set(holding.values())
        here = robot.get("location")
        out: list[tuple[str, dict[str, Any], str | None]] = []
        out += [(TOOL_MOVE_TO, {"target": loc}, None) for loc in LOCATIONS if loc != here]
        out += [(TOOL_MOVE_TO, {"target": name}, None) for name, _ in objects
                if name not in held and (here is None or where.get(name) != here)]
        out += [(TOOL_GRASP, {"object": name}, None) for name, _ in objects if name not in held]
        out += [(TOOL_PLACE, {"location": loc, "hand": hand}, name) for hand, name in sorted(holding.items())
                for loc in LOCATIONS]
        out.append(("done", {}, None))
        return out

    @staticmethod
    async def _argmax(ctx: EpisodeContext, affordance: Affordance, candidates: list[tuple[str, dict[str, Any],
                      str | None]], say: np.ndarray, excluded: set) -> tuple[int, dict[int, float | None]]:
        """argmax_i say_i × can_i, asking the affordance in order of falling say (exact: can ≤ 1)."""
        best, best_score = len(candidates) - 1, -1.0
        scored: dict[int, float | None] = {}
        for i in np.argsort(-say, kind="stable"):
            i = int(i)
            if say[i] <= best_score:
                break
            tool, args, _ = candidates[i]
            if tool == "done":
                can = 1.0
            elif _key(tool, args) in excluded:
                can = 0.0
            else:
                can = await affordance.p_success(ctx, tool, args)
            scored[i] = can
            if say[i] * can > best_score:
                best, best_score = i, float(say[i] * can)
        return best, scored


__all__ = ["SayCanPlanner", "AFFORDANCE_MODES"]
