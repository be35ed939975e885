"""Round-trip latency of our MCP server against a bare ``MCPServer`` that returns the same payloads.

    python bench/bench_mcp.py [--rounds 400] [--warmup 40] [--blocks 5] [--no-schema] [--mode auto] [--client ts]
    python bench/bench_mcp.py --profile [--tool query_scene|get_robot_state|invalid|refused] [--rounds 400]

Three stdio subprocesses, each driven by the official MCP Python SDK's ``Client`` from this one process:

* **ours**: ``ctm-mcp-server --sim --gate off`` (its MCAP log in a temporary directory);
* **bare**: ``bench/bare_server.py``, a plain ``MCPServer`` whose tools return, as a freshly built
  ``CallToolResult``, exactly the text block and structured content ours returned once (captured at start-up,
  checked equal before timing);
* **bare+schema** (left out with ``--no-schema``): the same, publishing our ``outputSchema``, so the SDK validates
  the structured content on the server (pydantic) and the ``Client`` on its side (jsonschema), as for ours. The gap
  bare → bare+schema is what publishing the output schema costs in the SDK; ours → bare+schema is our own code.

Calls, each on every server (one round = every call on every server, back to back, the servers' order rotated
from round to round, so that all of them see the same load; the e-stop of ours is latched for the whole run, so the
refused call is refused, and the bare servers return what ours returned in that state):

* ``query_scene {}`` and ``get_robot_state {}``;
* ``invalid``: ``grasp {"object": 1}`` (ours: the ``invalid_arguments`` error result; the bare ``grasp(object: str)``
  fails the SDK's argument validation: its own text-only error result);
* ``refused``: ``move_to {"target": "table"}`` (ours: ``estop_latched``; the bare one returns the same error result);
* ``echo {"text": "ping"}`` on the bare server only: the SDK's floor, for reference.

``--client ts``: the same rounds driven by the official TypeScript SDK's ``Client`` (``node``, the SDK installed by
``npm ci`` in ``tests/ts_client``; ``tests/ts_client/bench_round_trip.mjs``), which checks each result against the
listed ``outputSchema`` with its compiled ajv validator.

Printed: p50 and p99 of the round trip (``await client.call_tool``, the client's output-schema check included),
the size of each response (the result's JSON), the ratio ours / bare of the p50s (the issue's target: at most
1.2), and its spread: the ratio of the p50s in each of ``--blocks`` consecutive blocks of rounds (min–max), with
the load average before and after. Nothing here is part of the test suite.

``--profile``: our server in this process (``RobotSession`` + ``build_server``, the log in a temporary directory,
the e-stop latched), driven by the SDK's in-memory ``Client(server)``. First an A/B, alternated round by round, of
the same call with one cost taken away at a time by patching this process's objects (no server file is changed):
no ``/mcp/calls`` record (``dispatcher.log = None``), no robot-thread hop (the dispatcher's lock reads as held, so
the query is answered from the snapshot on the event loop, as an idle one is whenever the cache is current), no
server-side re-validation of the result against the output model (ours already skips it: the same either way), no
client-side jsonschema check; then the time of each stage (p50 wall per call, and the thread's CPU
time for the robot and log-writer threads), from wrappers put around the server's functions. Stages whose function
is not found (the code moved) are listed and skipped. In one process the client, the server and their threads share
one GIL, so the figures say where the time goes, not what a stdio client sees.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import anyio
from mcp import Client
from mcp.client.stdio import StdioServerParameters, stdio_client

HERE = Path(__file__).resolve().parent
OURS = [sys.executable, "-m", "ctm_mcp.server.cli", "--sim", "--gate", "off"]
BARE = [sys.executable, str(HERE / "bare_server.py")]

#: (label, tool, arguments, servers that take it)
CALLS: list[tuple[str, str, dict[str, Any], tuple[str, ...]]] = [
    ("query_scene", "query_scene", {}, ("ours", "bare", "bare+schema")),
    ("get_robot_state", "get_robot_state", {}, ("ours", "bare", "bare+schema")),
    ("invalid (grasp object=1)", "grasp", {"object": 1}, ("ours", "bare")),
    ("refused (move_to, e-stop)", "move_to", {"target": "table"}, ("ours", "bare")),
    ("echo (tiny payload)", "echo", {"text": "ping"}, ("bare",)),
]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CTM_MCP_AUTH_TOKEN"}
    env.setdefault("MUJOCO_GL", "egl")
    return env


@contextlib.asynccontextmanager
async def connect(argv: list[str], errlog: Path, mode: str) -> AsyncIterator[Client]:
    params = StdioServerParameters(command=argv[0], args=argv[1:], env=_env())
    with open(errlog, "w") as err:
        async with Client(stdio_client(params, errlog=err), mode=mode, read_timeout_seconds=120) as client:
            await client.list_tools()  # the output schemas, cached by the client before anything is timed
            yield client


def _text(result: Any) -> str:
    return "".join(c.text for c in result.content if getattr(c, "type", "") == "text")


def _size(result: Any) -> int:
    return len(result.model_dump_json(by_alias=True, exclude_none=True))


def _payload(result: Any) -> dict[str, Any]:
    return {"text": _text(result), "structured": result.structured_content, "is_error": bool(result.is_error)}


async def capture(ours: Client) -> dict[str, Any]:
    """Latch the e-stop, then what ours answers (the state the whole run measures)."""
    await ours.call_tool("stop", {})
    info = ours.server_info
    payloads: dict[str, Any] = {"server": {"name": info.name, "title": info.title, "version": info.version}
                                if info is not None else {}}
    for key, tool, args in (("query_scene", "query_scene", {}), ("get_robot_state", "get_robot_state", {}),
                            ("refused", "move_to", {"target": "table"})):
        payloads[key] = _payload(await ours.call_tool(tool, args))
    if payloads["query_scene"]["is_error"] or payloads["get_robot_state"]["is_error"] \
            or (payloads["refused"]["structured"] or {}).get("error") != "estop_latched":
        raise SystemExit(f"unexpected results from our server: {json.dumps(payloads)[:2000]}")
    return payloads


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))]


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def _print_table(args: argparse.Namespace, calls: list[tuple[str, str, dict[str, Any], tuple[str, ...]]],
                 times: dict[tuple[str, str], list[float]], sizes: dict[tuple[str, str], int], load_before: str,
                 load_after: str) -> None:
    n = args.rounds
    blocks = max(1, min(args.blocks, n // 10 or 1))
    edges = [n * i // blocks for i in range(blocks + 1)]
    head = (f"{'call':<27}{'server':<13}{'bytes':>7}{'p50 ms':>9}{'p99 ms':>9}{'mean':>8}   "
            f"{'ours/this p50':>13}{'per block':>18}{'p99':>7}")
    print(head)
    print("-" * len(head))
    for label, _, _, srv in calls:
        ours = times.get((label, "ours"))
        for s in srv:
            v = times[label, s]
            ratio = spread = r99 = ""
            if ours is not None and s != "ours":
                ratio = f"{statistics.median(ours) / statistics.median(v):.2f}x"
                per = [statistics.median(ours[a:b]) / statistics.median(v[a:b]) for a, b in zip(edges, edges[1:])]
                spread = f"{min(per):.2f}-{max(per):.2f}x"
                r99 = f"{pct(ours, 99) / pct(v, 99):.2f}x"
            print(f"{label:<27}{s:<13}{sizes[label, s]:>7}{statistics.median(v):>9.3f}{pct(v, 99):>9.3f}"
                  f"{statistics.fmean(v):>8.3f}   {ratio:>13}{spread:>18}{r99:>7}")
    print(f"ratio: ours p50 / this server's p50 (target for ours / bare: <= 1.2x; ours / bare+schema is our own code, "
          f"ours / bare also counts the SDK's and the client's work on the outputSchema); per block: the same ratio "
          f"in each of {blocks} blocks of {n // blocks} rounds (min-max); p99: ours p99 / this p99. "
          f"Load average (1, 5, 15 min) before {load_before}, after {load_after}; {os.cpu_count()} CPUs.")


async def bench(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="bench_mcp-") as tmp:
        if args.client == "ts":
            return _bench_ts(args, Path(tmp))
        return await _bench(args, Path(tmp))


TS_SCRIPT = HERE.parent / "tests" / "ts_client" / "bench_round_trip.mjs"


def _bench_ts(args: argparse.Namespace, tmp: Path) -> int:
    """The same rounds driven by the official TypeScript SDK's Client (``tests/ts_client/bench_round_trip.mjs``; its
    ``npm ci`` must have run): it spawns the servers, captures ours' payloads for the bare ones and times the calls."""
    import shutil
    import subprocess

    node = shutil.which("node")
    if node is None or not (TS_SCRIPT.parent / "node_modules" / "@modelcontextprotocol" / "sdk").is_dir():
        raise SystemExit("--client ts needs node and the TypeScript SDK (cd tests/ts_client && npm ci)")
    load_before = _load()
    t0 = time.perf_counter()
    out = subprocess.run([node, str(TS_SCRIPT), sys.executable, BARE[1], str(tmp), str(args.rounds), str(args.warmup),
                          *(["--no-schema"] if args.no_schema else [])], capture_output=True, text=True, env=_env(),
                         check=False)
    if out.returncode != 0:
        raise SystemExit(f"the TypeScript client failed ({out.returncode}): {out.stderr[-2000:]}")
    load_after = _load()
    data = json.loads(out.stdout)
    names = ["ours", "bare"] + ([] if args.no_schema else ["bare+schema"])
    calls = [(label, tool, a, tuple(s for s in srv if s in names)) for label, tool, a, srv in CALLS]
    times = {(label, s): v for label, per in data["times"].items() for s, v in per.items()}
    sizes = {(label, s): v for label, per in data["sizes"].items() for s, v in per.items()}
    print(f"TypeScript SDK {data['sdk']} Client (node {_node_version(node)}), stdio, "
          f"{args.rounds} rounds after {args.warmup} warm-up rounds, {time.perf_counter() - t0:.1f} s in all "
          f"(ours: {' '.join(OURS[1:])}, its e-stop latched); sizes are the result's JSON as the TS client holds it")
    _print_table(args, calls, times, sizes, load_before, load_after)
    return 0


def _node_version(node: str) -> str:
    import subprocess

    return subprocess.run([node, "--version"], capture_output=True, text=True, check=False).stdout.strip()


async def _bench(args: argparse.Namespace, tmp: Path) -> int:
    names = ["ours", "bare"] + ([] if args.no_schema else ["bare+schema"])
    calls = [(label, tool, a, tuple(s for s in srv if s in names)) for label, tool, a, srv in CALLS]
    async with contextlib.AsyncExitStack() as stack:
        t0 = time.perf_counter()
        clients: dict[str, Client] = {
            "ours": await stack.enter_async_context(
                connect([*OURS, "--log-dir", str(tmp / "runs")], tmp / "ours.stderr", args.mode))}
        payloads = await capture(clients["ours"])
        (tmp / "payloads.json").write_text(json.dumps(payloads))
        clients["bare"] = await stack.enter_async_context(
            connect([*BARE, str(tmp / "payloads.json")], tmp / "bare.stderr", args.mode))
        if "bare+schema" in names:
            clients["bare+schema"] = await stack.enter_async_context(
                connect([*BARE, str(tmp / "payloads.json"), "--schema"], tmp / "bare-schema.stderr", args.mode))
        print(f"servers up in {time.perf_counter() - t0:.1f} s (ours: {' '.join(OURS[1:])}); the e-stop of ours is "
              f"latched for the run; {args.rounds} rounds after {args.warmup} warm-up rounds, client mode "
              f"{args.mode}, Python {sys.version.split()[0]}")

        # The same answers, byte for byte (text block and structured content), and their sizes.
        sizes: dict[tuple[str, str], int] = {}
        for label, tool, a, srv in calls:
            first = None
            for s in srv:
                r = await clients[s].call_tool(tool, a)
                sizes[label, s] = _size(r)
                got = (_text(r), r.structured_content, bool(r.is_error))
                if first is None:
                    first = got
                elif tool != "grasp" and got != first:
                    raise SystemExit(f"{label}: {s} does not return what ours does")

        times: dict[tuple[str, str], list[float]] = {(label, s): [] for label, _, _, srv in calls for s in srv}
        load_before = _load()
        for rnd in range(args.warmup + args.rounds):
            for label, tool, a, srv in calls:
                k = rnd % len(srv)
                for s in srv[k:] + srv[:k]:  # rotate who goes first
                    client = clients[s]
                    t = time.perf_counter_ns()
                    await client.call_tool(tool, a)
                    dt = (time.perf_counter_ns() - t) / 1e6
                    if rnd >= args.warmup:
                        times[label, s].append(dt)
        load_after = _load()

    _print_table(args, calls, times, sizes, load_before, load_after)
    return 0


# --------------------------------------------------------------------------------------------------- --profile

#: (module, attribute path, label): the stages timed by --profile, outermost first
STAGES = [
    ("mcp.client.session", "ClientSession.call_tool", "client: call_tool, whole round trip"),
    ("mcp.client.session", "ClientSession.validate_tool_result", "client: jsonschema check of the result"),
    ("ctm_mcp.server.app", "RobotTool.run", "server: our tool, whole"),
    ("mcp.server.mcpserver.utilities.func_metadata", "FuncMetadata.validate_arguments", "  SDK: argument model"),
    ("ctm_mcp.server.dispatch", "Dispatcher.begin_call", "  begin_call (CallTrace)"),
    ("ctm_mcp.server.dispatch", "Dispatcher.query_scene", "  Dispatcher.query_scene"),
    ("ctm_mcp.server.dispatch", "Dispatcher.robot_state", "  Dispatcher.robot_state"),
    ("ctm_mcp.server.robot_thread", "RobotThread.run", "    RobotThread.run (hop + robot read)"),
    ("ctm_mcp.server.dispatch", "Dispatcher._read_scene", "      robot thread: _read_scene (cache not current)"),
    ("ctm_mcp.server.dispatch", "Dispatcher._read_robot_state",
     "      robot thread: _read_robot_state (cache not current)"),
    ("ctm_mcp.server.dispatch", "Dispatcher.scene_report", "    SceneReport model"),
    ("ctm_mcp.server.dispatch", "Dispatcher.robot_state_report", "    RobotStateReport model"),
    ("ctm_mcp.server.app", "_sentence", "  sentence"),
    ("ctm_mcp.server.app", "ok_result", "  ok_result"),
    ("ctm_mcp.server.app", "_json", "    model_dump(mode=json)"),
    ("ctm_mcp.server.app", "_text", "    text block (json.dumps)"),
    ("mcp.server.mcpserver.utilities.func_metadata", "FuncMetadata.convert_result",
     "  SDK: convert_result (ours skips the re-validation)"),
    ("ctm_mcp.server.dispatch", "Dispatcher.motion", "  Dispatcher.motion (the refusal)"),
    ("ctm_mcp.server.app", "_validation_failure", "  ToolFailure from the ValidationError"),
    ("ctm_mcp.server.app", "error_result", "  error_result"),
    ("ctm_mcp.server.dispatch", "Dispatcher.end_call", "  end_call (CallRecord + log_call)"),
    ("ctm_mcp.server.log_writer", "SessionLog.log_call", "    log_call (enqueue, wake the writer)"),
    ("ctm_mcp.server.log_writer", "SessionLog._process", "writer thread: one record, whole"),
    ("ctm_mcp.server.log_writer", "encode", "  encode (pydantic; to_jsonable if not plain JSON)"),
    ("ctm_mcp.server.log_parts", "PartWriter._flush_part", "  flush the chunk (on the timer, not per record)"),
]


#: --tool: (tool, arguments, an error result expected)
PROFILED: dict[str, tuple[str, dict[str, Any], bool]] = {
    "query_scene": ("query_scene", {}, False), "get_robot_state": ("get_robot_state", {}, False),
    "invalid": ("grasp", {"object": 1}, True), "refused": ("move_to", {"target": "table"}, True)}


def _wrap(owner: Any, name: str, key: str, wall: dict[str, list[int]], cpu: dict[str, list[int]], on: list[bool]
          ) -> Any:
    import functools
    import inspect

    fn = getattr(owner, name)
    if inspect.iscoroutinefunction(fn):
        @functools.wraps(fn)
        async def aw(*a: Any, **k: Any) -> Any:
            t = time.perf_counter_ns()
            try:
                return await fn(*a, **k)
            finally:
                if on[0]:
                    wall[key].append(time.perf_counter_ns() - t)
        setattr(owner, name, aw)
    else:
        @functools.wraps(fn)
        def w(*a: Any, **k: Any) -> Any:
            t, c = time.perf_counter_ns(), time.thread_time_ns()
            try:
                return fn(*a, **k)
            finally:
                if on[0]:
                    wall[key].append(time.perf_counter_ns() - t)
                    cpu[key].append(time.thread_time_ns() - c)
        setattr(owner, name, w)
    return fn


async def profile(args: argparse.Namespace) -> int:
    import importlib

    from mcp.client.session import ClientSession

    from ctm_mcp.server.app import build_server
    from ctm_mcp.server.session import RobotSession

    tool, arguments, expect_error = PROFILED[args.tool]
    n = args.rounds
    with tempfile.TemporaryDirectory(prefix="bench_mcp-") as tmp:
        session = await anyio.to_thread.run_sync(lambda: RobotSession.open(log_dir=Path(tmp)))
        try:
            d = session.dispatcher
            server = build_server(d, version="bench")
            fm = next(t for t in server._tool_manager.list_tools() if t.name == tool).fn_metadata
            schema, log, validate = fm.output_schema, d.log, ClientSession.validate_tool_result

            class _Held:  # the dispatcher's exclusive lock, read as held: queries answer from the snapshot
                @staticmethod
                def locked() -> bool:
                    return True

            async def no_check(self: Any, name: str, result: Any) -> None:
                return None

            variants = ["as is", "no call log", "no thread hop", "no server re-validation", "no client check",
                        "no log, no hop", "all four"]
            removes = {"as is": (), "no call log": ("log",), "no thread hop": ("hop",),
                       "no server re-validation": ("srv",), "no client check": ("cli",),
                       "no log, no hop": ("log", "hop"), "all four": ("log", "hop", "srv", "cli")}

            def apply(v: str) -> None:
                r = removes[v]
                d.log = None if "log" in r else log
                if "hop" in r:
                    d._lock = lambda: _Held
                else:
                    d.__dict__.pop("_lock", None)
                fm.output_schema = None if "srv" in r else schema
                ClientSession.validate_tool_result = no_check if "cli" in r else validate

            async def drain() -> None:
                if log is not None:
                    await anyio.to_thread.run_sync(log.sync)

            times: dict[str, list[float]] = {v: [] for v in variants}
            async with Client(server) as client:
                await client.list_tools()
                await client.call_tool("stop", {})
                for rnd in range(args.warmup + n):
                    k = rnd % len(variants)
                    for v in variants[k:] + variants[:k]:
                        apply(v)
                        t = time.perf_counter_ns()
                        result = await client.call_tool(tool, arguments)
                        dt = (time.perf_counter_ns() - t) / 1e3
                        if bool(result.is_error) != expect_error:
                            raise SystemExit(f"{tool} failed ({v}): {_text(result)[:500]}")
                        if rnd >= args.warmup:
                            times[v].append(dt)
                apply("as is")
                base = statistics.median(times["as is"])
                print(f"{tool} {json.dumps(arguments)}, in-process Client(server), {n} rounds, one cost taken away "
                      "at a time:")
                for v in variants:
                    m = statistics.median(times[v])
                    print(f"  {v:<26} p50 {m:7.0f} us  saves {base - m:6.0f} us   p99 {pct(times[v], 99):7.0f} us")

                # the stages, from wrappers around the server's functions
                wall: dict[str, list[int]] = {}
                cpu: dict[str, list[int]] = {}
                on = [False]
                undo, missing = [], []
                for mod, path, label in STAGES:
                    try:
                        owner: Any = importlib.import_module(mod)
                        *outer, name = path.split(".")
                        for part in outer:
                            owner = getattr(owner, part)
                        getattr(owner, name)
                    except (ImportError, AttributeError):
                        missing.append(f"{mod}.{path}")
                        continue
                    wall[label], cpu[label] = [], []
                    undo.append((owner, name, _wrap(owner, name, label, wall, cpu, on)))
                try:
                    for _ in range(args.warmup):
                        await client.call_tool(tool, arguments)
                    await drain()  # the writer thread's backlog is not this phase's
                    on[0] = True
                    for _ in range(n):
                        await client.call_tool(tool, arguments)
                    await drain()
                    on[0] = False
                finally:
                    for owner, name, fn in reversed(undo):
                        setattr(owner, name, fn)
        finally:
            await anyio.to_thread.run_sync(session.close)
    print(f"stages of {tool} ({n} calls): p50 per call of the wall time, and of the calling thread's CPU time "
          "(sync functions)")
    for _, _, label in STAGES:
        v = wall.get(label)
        if not v:
            continue
        c = f"{statistics.median(cpu[label]) / 1e3:8.1f}" if cpu.get(label) else " " * 8
        print(f"  {label:<52}{statistics.median(v) / 1e3:8.1f} us {c} us CPU  ({len(v) / n:.0f}x per call)")
    hop, read = wall.get(STAGES[7][2]), wall.get(STAGES[8][2]) or wall.get(STAGES[9][2])
    if hop and read:
        print(f"  robot-thread hop alone (RobotThread.run - the read, p50s): "
              f"{(statistics.median(hop) - statistics.median(read)) / 1e3:.1f} us")
    if missing:
        print("not found (skipped): " + ", ".join(missing))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=400, help="timed rounds (default 400)")
    p.add_argument("--warmup", type=int, default=40, help="untimed rounds first (default 40)")
    p.add_argument("--blocks", type=int, default=5, help="blocks of rounds for the ratio's spread (default 5)")
    p.add_argument("--no-schema", action="store_true", help="leave out the bare server with our outputSchema")
    p.add_argument("--mode", default="auto", help="the Client's connect mode: auto (default) or legacy")
    p.add_argument("--client", choices=("python", "ts"), default="python",
                   help="the client that drives the servers: the Python SDK's (default) or the official TypeScript "
                        "SDK's (node, tests/ts_client after npm ci)")
    p.add_argument("--profile", action="store_true", help="profile our server's round trip in this process instead")
    p.add_argument("--tool", default="query_scene", choices=list(PROFILED),
                   help="the call --profile measures (default query_scene; invalid: grasp object=1; refused: "
                   "move_to while the e-stop is latched)")
    args = p.parse_args()
    return anyio.run(profile if args.profile else bench, args)


if __name__ == "__main__":
    raise SystemExit(main())
