"""The MCP face of the robot: the ten tools and four resources on an ``MCPServer``.

Each tool is registered from its pydantic argument and result models (:mod:`ctm_mcp.schemas.tools`): the argument
model is the published ``inputSchema`` and validates every call before the dispatcher sees it; the ``outputSchema``
is "the result model or a ToolFailure" (:data:`~ctm_mcp.schemas.tools.TOOL_OUTPUTS`), so error results validate
against it too (the TypeScript SDK checks them). Every call, rejected ones included, is logged on ``/mcp/calls``.

Results: structured content (the result model), and a text block that says the same (one sentence, then the
same JSON) for clients that read only text; ``look`` adds the PNG as image content. A failure is a result flagged
``isError`` whose text says what went wrong and what to try, with a :class:`~ctm_mcp.schemas.tools.ToolFailure`
as structured content: ``invalid_arguments`` when the arguments fail their model, ``internal`` when the tool
itself crashed (the server carries on). JSON-RPC errors are left to the SDK for protocol faults.
"""

from __future__ import annotations

import base64
import contextvars
import json
import logging
from typing import Any

from mcp.server.mcpserver import Context, MCPServer
from mcp.server.mcpserver.exceptions import ToolError, UnexpectedToolError

# Not the SDK's public API: each tool is a Tool built from our own argument model (FuncMetadata with an ArgModelBase
# subclass), because MCPServer.add_tool / @tool derive the input schema from the handler's signature. A signature
# cannot publish the argument model itself as the inputSchema (additionalProperties false, the model's title,
# descriptions and validators): a model-typed parameter is published nested under its name. So pyproject.toml pins
# the SDK to the minor release these internals are tested against.
from mcp.server.mcpserver.tools import Tool
from mcp.server.mcpserver.utilities.func_metadata import ArgModelBase, FuncMetadata
from mcp_types import CallToolResult, ImageContent, TextContent, ToolAnnotations
from pydantic import BaseModel, ValidationError, create_model

from ctm_mcp.robot.tools import REGISTRY, MotionTool
from ctm_mcp.schemas import log as L
from ctm_mcp.schemas import tools as T
from ctm_mcp.server.dispatch import CallTrace, Dispatcher, ToolRejection

_log = logging.getLogger(__name__)

INSTRUCTIONS = " ".join("""\
A simulated Unitree G1 humanoid in a kitchen (MuJoCo). Locations: close counter, far counter, table, trash can,
user. Call query_scene first for the object names (coke, coke_2, water_bottle, ...) and what each hand holds.
A typical task: move_to the object's location, grasp the object, move_to the destination, place it there.
Motions run one at a time (a second one is 'busy' unless called with wait=true). stop latches an emergency stop
that halts any motion at once; motions refuse until resume. Failed calls return an error result saying what to
try next.""".split())

_current_call: contextvars.ContextVar[CallTrace | None] = contextvars.ContextVar("ctm_mcp_call", default=None)

_MOTION_NOTE = (" Blocks until the motion ends (seconds of simulated time; progress notifications are sent when "
                "the request carries a progress token). Cancelling the request halts the motion and leaves the "
                "robot holding still.")


def _motion_info(tool: MotionTool) -> tuple[str, str, ToolAnnotations]:
    """A motion tool's title, description and annotations, from the tool itself."""
    return (tool.title, tool.description + _MOTION_NOTE,
            ToolAnnotations(title=tool.title, read_only_hint=False, destructive_hint=True,
                            idempotent_hint=tool.idempotent, open_world_hint=False))


#: name -> (title, description, annotations)
TOOL_INFO: dict[str, tuple[str, str, ToolAnnotations]] = {
    T.TOOL_QUERY_SCENE: (
        "Query the scene",
        "The robot (base x, y, yaw; the location it stands at; what each hand holds; e-stop and busy state), the "
        "named locations with their positions, and every object (name, kind, position, location or null, held_by "
        "or null). Answers at once, also while a motion runs (then from the control loop's last snapshot, "
        "'stale': true).",
        ToolAnnotations(title="Query the scene", read_only_hint=True, idempotent_hint=True, open_world_hint=False)),
    T.TOOL_ASSESS: (
        "Assess a motion",
        "Ask the thinking layer (the CTM gate) how a move_to, grasp or place call would go, without running it: "
        "the predicted outcome (success, infeasible, unsafe, fail), the probability of success, the certainty and "
        "what the gate would decide. Moves nothing and does not advance the gate's thinking state. Needs the "
        "server to run with --gate on or --gate shadow.",
        ToolAnnotations(title="Assess a motion", read_only_hint=True, idempotent_hint=True, open_world_hint=False)),
    **{name: _motion_info(tool) for name, tool in REGISTRY.items()},
    T.TOOL_LOOK: (
        "Look through a camera",
        "Render the robot's head camera: the RGB frame comes back as PNG image content, with its size and the "
        "names of the objects in view as structured content. Moves nothing.",
        ToolAnnotations(title="Look through a camera", read_only_hint=True, idempotent_hint=True,
                        open_world_hint=False)),
    T.TOOL_GET_ROBOT_STATE: (
        "Get the robot state",
        "Joint names, positions (rad), velocities (rad/s), commanded and filtered torques (N m), motor PWM duty, "
        "the base pose and the contact forces on the hands. Answers at once, also while a motion runs.",
        ToolAnnotations(title="Get the robot state", read_only_hint=True, idempotent_hint=True,
                        open_world_hint=False)),
    T.TOOL_STOP: (
        "Emergency stop",
        "Latch the emergency stop: a running motion halts within one control step and the robot is damped to "
        "rest; every motion and reset_scene then refuses until resume. Always answers at once.",
        ToolAnnotations(title="Emergency stop", read_only_hint=False, destructive_hint=False, idempotent_hint=True,
                        open_world_hint=False)),
    T.TOOL_RESUME: (
        "Release the emergency stop",
        "Release the latched emergency stop (after a halted motion has ended), so motions are allowed again.",
        ToolAnnotations(title="Release the emergency stop", read_only_hint=False, destructive_hint=False,
                        idempotent_hint=True, open_world_hint=False)),
    T.TOOL_RESET_SCENE: (
        "Reset the scene",
        "Rebuild the kitchen from a scene spec and a seed (left out: the current ones), with the robot standing "
        "at its start. Everything in the current world is lost. Refused while the emergency stop is latched.",
        ToolAnnotations(title="Reset the scene", read_only_hint=False, destructive_hint=True, idempotent_hint=True,
                        open_world_hint=False)),
}


# ---------------------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------------------


def _json(model: BaseModel) -> dict[str, Any]:
    return model.model_dump(mode="json")


def _text(sentence: str, content: dict[str, Any]) -> TextContent:
    # json.dumps of the structured content, as the tool contract has it (ASCII, Python's float text), rendered once.
    return TextContent(type="text", text=f"{sentence}\n{json.dumps(content, separators=(',', ':'))}")


def ok_result(report: BaseModel, sentence: str, extra: list[Any] | None = None) -> CallToolResult:
    content = _json(report)
    return CallToolResult(content=[*(extra or []), _text(sentence, content)], structured_content=content)


def failure_sentence(message: str, hint: str) -> str:
    """The first line of a failure's text block: the message as a sentence (a full stop added where it has none),
    then the hint."""
    end = "" if message.rstrip().endswith((".", "!", "?")) else "."
    return f"Error: {message.rstrip()}{end} Try: {hint}"


def error_result(fail: T.ToolFailure) -> CallToolResult:
    content = _json(fail)
    sentence = failure_sentence(fail.message, fail.hint)
    return CallToolResult(content=[_text(sentence, content)], structured_content=content, is_error=True)


def _validation_failure(tool: str, exc: ValidationError) -> T.ToolFailure:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "args") or "arguments"
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return T.ToolFailure(tool=tool, error="invalid_arguments",
                         message=f"invalid arguments for {tool}: " + "; ".join(parts) + ". Nothing moved.",
                         hint="Fix the arguments to match the tool's input schema (see tools/list).")


def _internal_failure(tool: str, exc: ToolError) -> T.ToolFailure:
    """A tool that crashed (a bug, not the caller's arguments): the exception's own text stays in the server log."""
    cause = exc.__cause__ if exc.__cause__ is not None else exc
    return T.ToolFailure(tool=tool, error="internal",
                         message=f"{tool} failed with an internal error ({type(cause).__name__}); the server is "
                         "still running.",
                         hint="Call query_scene to see where the robot and the objects are now, then retry; the "
                         "server's log has the details.")


def _sentence(tool: str, report: BaseModel) -> str:
    if isinstance(report, T.MotionReport):
        return f"{tool}: {report.reason} ({report.message}) after {report.duration_s:.2f} s of sim time."
    if isinstance(report, T.SceneReport):
        held = [f"{h}: {o}" for h, o in (("left", report.robot.holding.left), ("right", report.robot.holding.right))
                if o]
        where = report.robot.location or f"x={report.robot.base.x:.2f}, y={report.robot.base.y:.2f}"
        objs = ", ".join(f"{o.name} ({o.held_by + ' hand' if o.held_by else o.location or 'loose'})"
                         for o in report.objects) or "no objects"
        stop = " E-stop latched." if report.robot.estop_latched else ""
        busy = f" Busy: {report.robot.busy}." if report.robot.busy else ""
        return (f"Robot at {where}, holding {', '.join(held) or 'nothing'}.{stop}{busy} Objects: {objs}.")
    if isinstance(report, T.LookReport):
        return (f"{report.camera} camera, {report.width}x{report.height} PNG; in view: "
                f"{', '.join(report.visible) or 'no objects'}.")
    if isinstance(report, T.RobotStateReport):
        return f"Robot state at sim time {report.sim_time_s:.3f} s: {len(report.joint_names)} joints."
    if isinstance(report, T.ResetReport):
        return f"Scene reset: {report.scene} (seed {report.seed})."
    if isinstance(report, (T.StopReport, T.ResumeReport)):
        return report.message
    if isinstance(report, T.AssessReport):
        if report.source == "checks":   # the call cannot be made: the CTM is not asked, the checks say why
            return f"The precondition checks would refuse {report.tool} ({report.reason}): {report.message}"
        return (f"The gate would {report.decision} {report.tool}: it predicts {report.predicted} "
                f"(P(success) {report.p_success:.2f}, certainty {report.certainty:.2f}).")
    return f"{tool}: done."


# ---------------------------------------------------------------------------------------------------------------------
# Tools
# ---------------------------------------------------------------------------------------------------------------------


class RobotTool(Tool):
    """A tool whose every call, accepted or rejected, is logged on ``/mcp/calls``, and whose failures all come back
    as structured error results: ``invalid_arguments`` for arguments that fail the argument model (the SDK's plain
    ``ToolError`` caused by a ``ValidationError``), ``internal`` for anything else (``UnexpectedToolError``: the tool
    crashed, even when what it raised was a ``ValidationError`` of its own)."""

    dispatcher: Any = None

    async def run(self, arguments: dict[str, Any], context: Any, convert_result: bool = False) -> Any:
        trace = self.dispatcher.begin_call(self.name, arguments)
        token = _current_call.set(trace)
        try:
            try:
                result = await super().run(arguments, context, convert_result=convert_result)
            except ToolError as exc:
                if not isinstance(exc, UnexpectedToolError) and isinstance(exc.__cause__, ValidationError):
                    result = error_result(_validation_failure(self.name, exc.__cause__))
                else:
                    _log.error("%s failed with an internal error", self.name, exc_info=exc.__cause__ or exc)
                    result = error_result(_internal_failure(self.name, exc))
        except BaseException as exc:
            if not isinstance(exc, ToolError):  # cancelled (by the client or at shutdown), or an SDK crash
                self.dispatcher.end_call(trace, trace.partial_result, True,
                                         f"the call was cancelled ({type(exc).__name__}); nothing more will run")
            raise
        finally:
            _current_call.reset(token)
        if isinstance(result, CallToolResult):
            error = None
            if result.is_error:
                error = (result.structured_content or {}).get("message") or " ".join(
                    c.text for c in result.content if isinstance(c, TextContent))
            self.dispatcher.end_call(trace, result.structured_content, bool(result.is_error), error)
        return result


class _WholeArgs(ArgModelBase):
    """An SDK argument model that hands the validated arguments to the handler whole, as ``args`` (the SDK's own
    spreads the fields into keyword arguments)."""

    def model_dump_one_level(self) -> dict[str, Any]:
        return {"args": self}


def _arg_model(name: str, args_model: type[BaseModel]) -> type[ArgModelBase]:
    """The SDK's argument model for one tool: our model's fields and validators, handed to the handler whole."""
    return create_model(f"{name}_arguments", __base__=(args_model, _WholeArgs))


class _OwnResults(FuncMetadata):
    """The SDK's metadata of one of our tools, less its re-validation of our results: every handler returns a
    ``CallToolResult`` whose structured content is the JSON dump of a report (or ``ToolFailure``) model that
    pydantic validated when it was built, so checking it again against the output model (the SDK does, for a
    ``CallToolResult`` that is not an error) proves nothing new. Anything else is converted the SDK's way."""

    def convert_result(self, result: Any) -> Any:
        if isinstance(result, CallToolResult):
            return result
        return super().convert_result(result)


def _make_tool(dispatcher: Dispatcher, name: str, handler: Any) -> RobotTool:
    title, description, annotations = TOOL_INFO[name]
    args_model, output_model = T.TOOL_ARGS[name], T.TOOL_OUTPUTS[name]
    return RobotTool(
        fn=handler, name=name, title=title, description=description,
        parameters=args_model.model_json_schema(),
        fn_metadata=_OwnResults(arg_model=_arg_model(name, args_model), output_model=output_model,
                                 output_schema=T.output_schema(name)),
        is_async=True, context_kwarg="ctx", annotations=annotations, dispatcher=dispatcher,
    )


def _trace(d: Dispatcher, tool: str) -> CallTrace:
    trace = _current_call.get()
    return trace if trace is not None else d.begin_call(tool, {})


class _LastAnswer:
    """A query tool's last result and what it was made of (:meth:`Dispatcher.view_key`): asked again with nothing
    changed (an idle robot polled, or twice between two snapshots of a motion), it answers with a copy of that
    result instead of building the report, its JSON and its text again."""

    __slots__ = ("_key", "_result")

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._result: CallToolResult | None = None

    def get(self, key: tuple) -> CallToolResult | None:
        last = self._key
        if last is None or self._result is None or last[0] is not key[0] or last[1:] != key[1:]:
            return None
        return self._result.model_copy()   # a result of its own per call (the SDK may stamp it)

    def put(self, key: tuple, result: CallToolResult) -> CallToolResult:
        self._key, self._result = key, result
        return result.model_copy()


def _tool_handlers(d: Dispatcher) -> dict[str, Any]:
    async def guarded(tool: str, run: Any) -> CallToolResult:
        try:
            return await run()
        except ToolRejection as exc:
            return error_result(exc.failure)

    scene_answer, state_answer = _LastAnswer(), _LastAnswer()

    async def answer(tool: str, last: _LastAnswer, view_fn: Any, report_fn: Any) -> CallToolResult:
        """A query's result: the last one again while nothing it was made of changed, else built afresh."""
        view = await view_fn()
        key = d.view_key(*view)
        cached = last.get(key)
        if cached is not None:
            return cached
        report = report_fn(*view)
        return last.put(key, ok_result(report, _sentence(tool, report)))

    async def query_scene(args: T.QuerySceneArgs, ctx: Context) -> CallToolResult:
        return await guarded(T.TOOL_QUERY_SCENE, lambda: answer(T.TOOL_QUERY_SCENE, scene_answer, d.scene_view,
                                                                   d.scene_report))

    def motion(tool: MotionTool) -> Any:
        async def handler(args: BaseModel, ctx: Context) -> CallToolResult:
            async def progress(fraction: float, message: str | None) -> None:
                await ctx.report_progress(fraction, 1.0, message)

            async def run() -> CallToolResult:
                report = await d.motion(_trace(d, tool.name), tool, args, progress)
                return ok_result(report, _sentence(tool.name, report))
            return await guarded(tool.name, run)
        handler.__name__ = tool.name
        return handler

    async def look(args: T.LookArgs, ctx: Context) -> CallToolResult:
        async def run() -> CallToolResult:
            frame = await d.look(args)
            image = ImageContent(type="image", data=base64.b64encode(frame.png).decode("ascii"), mime_type="image/png")
            return ok_result(frame.report, _sentence(T.TOOL_LOOK, frame.report), extra=[image])
        return await guarded(T.TOOL_LOOK, run)

    async def get_robot_state(args: T.RobotStateArgs, ctx: Context) -> CallToolResult:
        return await guarded(T.TOOL_GET_ROBOT_STATE, lambda: answer(T.TOOL_GET_ROBOT_STATE, state_answer,
                                                                       d.robot_state_view, d.robot_state_report))

    async def assess(args: T.AssessArgs, ctx: Context) -> CallToolResult:
        async def run() -> CallToolResult:
            report = await d.assess(args)
            return ok_result(report, _sentence(T.TOOL_ASSESS, report))
        return await guarded(T.TOOL_ASSESS, run)

    async def stop(args: T.StopArgs, ctx: Context) -> CallToolResult:
        report = d.stop()
        return ok_result(report, _sentence(T.TOOL_STOP, report))

    async def resume(args: T.ResumeArgs, ctx: Context) -> CallToolResult:
        report = await d.resume()
        return ok_result(report, _sentence(T.TOOL_RESUME, report))

    async def reset_scene(args: T.ResetSceneArgs, ctx: Context) -> CallToolResult:
        async def run() -> CallToolResult:
            report = await d.reset_scene(args, _trace(d, T.TOOL_RESET_SCENE))
            return ok_result(report, _sentence(T.TOOL_RESET_SCENE, report))
        return await guarded(T.TOOL_RESET_SCENE, run)

    return {
        T.TOOL_QUERY_SCENE: query_scene, **{name: motion(tool) for name, tool in REGISTRY.items()},
        T.TOOL_LOOK: look, T.TOOL_GET_ROBOT_STATE: get_robot_state,
        T.TOOL_STOP: stop, T.TOOL_RESUME: resume, T.TOOL_RESET_SCENE: reset_scene, T.TOOL_ASSESS: assess,
    }


# ---------------------------------------------------------------------------------------------------------------------
# Server
# ---------------------------------------------------------------------------------------------------------------------


def build_server(dispatcher: Dispatcher, *, name: str = "ctm-mcp", version: str = "",
                 token_verifier: Any = None, auth: Any = None, log_level: str = "WARNING") -> MCPServer:
    """An ``MCPServer`` with the ten tools and the four resources, all going through ``dispatcher``."""
    handlers = _tool_handlers(dispatcher)
    tools = [_make_tool(dispatcher, name_, handlers[name_]) for name_ in T.TOOL_NAMES]
    server = MCPServer(name, title="CTM-MCP kitchen robot", version=version, instructions=INSTRUCTIONS,
                       tools=tools, token_verifier=token_verifier, auth=auth, log_level=log_level)

    @server.resource(T.RESOURCE_ROBOT_STATE, name="robot_state", title="Robot state",
                     description="The get_robot_state report as JSON (from the last snapshot while a motion runs).",
                     mime_type="application/json")
    async def robot_state_resource() -> str:
        return (await dispatcher.robot_state()).model_dump_json()

    @server.resource(T.RESOURCE_SCENE_OBJECTS, name="scene_objects", title="Scene objects",
                     description="Every object: name, kind, position, location, held_by (JSON).",
                     mime_type="application/json")
    async def scene_objects_resource() -> str:
        report = await dispatcher.query_scene()
        return json.dumps({"sim_time_s": report.sim_time_s, "stale": report.stale, "scene": report.scene,
                           "seed": report.seed, "objects": [o.model_dump(mode="json") for o in report.objects]})

    @server.resource(T.RESOURCE_LOG_CURRENT, name="log_current", title="Session log",
                     description="The session's MCAP log file: its path and the messages written per topic.",
                     mime_type="application/json")
    async def log_resource() -> str:
        log = dispatcher.log
        if log is None:
            return json.dumps({"path": None, "closed": True, "counts": {}, "errors": 0, "dropped": 0,
                               "compression": "none"})
        return T.LogStatus(path=str(log.path.resolve()), closed=log.closed, counts=log.counts(timeout_s=1.0),
                           errors=log.errors, dropped=log.dropped, compression=log.compression).model_dump_json()

    @server.resource(T.RESOURCE_CTM_LAST_TRACE, name="ctm_last_trace", title="Last gate trace",
                     description="The thinking layer's latest decision: verdict, per-slab certainty, ε and affect "
                     "norm, and the call's real outcome (JSON; null while the gate is off or before any motion).",
                     mime_type="application/json")
    async def last_trace_resource() -> str:
        return json.dumps(L.to_jsonable(dispatcher.last_trace()))

    return server


__all__ = ["build_server", "RobotTool", "TOOL_INFO", "INSTRUCTIONS", "ok_result", "error_result"]
