"""Soak and hostile-input benchmark: the server as a real subprocess, driven by the official MCP Python SDK client
over Streamable HTTP on loopback, printing every figure in one run.

    python bench/soak.py                  # the full run (about 4 minutes on 2 cores)
    python bench/soak.py --quick          # small counts, to check the script itself (about 40 s)

1. **Fuzzed invalid calls** (10,000): wrong types, unknown fields, NaN and infinities as strings, huge numbers,
   unknown names, long strings, garbage nesting, for every tool. Counted: server crashes, protocol errors (a JSON-RPC
   error instead of an error result), calls accepted that should not have been, and state changes (the scene and
   every joint compared before and after).
2. **Memory under `look`**: the server's RSS after the first `look`, then after 500 `look` calls of random valid
   sizes (target: growth < 100 MB).
3. **Hostile scene specs**: the time from request to refusal for each, and that the world did not change.
4. **16 HTTP clients for 60 s**, each its own MCP session, mixing queries, `look` and invalid calls: errors,
   latency p50/p99, RSS growth.
5. **MCAP bytes per episode**: a fresh server runs the coke task (move_to, grasp, move_to, place); the size of its
   session log.

Everything runs against 127.0.0.1 only; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import anyio
from mcp import Client
from mcp.client.streamable_http import streamable_http_client

SERVER = [sys.executable, "-m", "ctm_mcp.server.cli"]
TOOLS = ("query_scene", "move_to", "grasp", "place", "look", "get_robot_state", "assess", "reset_scene")
HOSTILE_SPECS = {
    "100,000,000 cokes": "100000000 cokes on table",
    "a 3,000-digit count": "9" * 3000 + " cokes on table",
    "31 objects": ", ".join(["coke on table"] * 31),
    "4,001 characters": "c" * 4001,
    "ten cokes on one table": "ten cokes on table",
    "1,000 clauses of junk": ", ".join(["zz"] * 1000)[:3999],
}


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    log_dir: Path

    @property
    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
        return float("nan")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start_server(workdir: Path, *args: str) -> Server:
    workdir.mkdir(parents=True, exist_ok=True)
    err_path = workdir / "server.stderr"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("CTM_MCP_AUTH_TOKEN", None)
    with open(err_path, "wb") as err:
        proc = subprocess.Popen([*SERVER, "--sim", "--http", "--port", "0", "--log-dir", str(workdir / "runs"),
                                 "--gate", "off", *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        m = re.search(r"serving (http://\S+/mcp)", err_path.read_text(errors="replace"))
        if m:
            return Server(proc, m.group(1), workdir / "runs")
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited: {err_path.read_text(errors='replace')}")
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError("the server did not start in 120 s")


def connect(url: str) -> Client:
    return Client(streamable_http_client(url), read_timeout_seconds=120)


# --------------------------------------------------------------------------------------------------------- fuzzing


def _bad_str(rng: random.Random) -> Any:
    """A value no string argument accepts: another type, or a string over the field's length bound."""
    return rng.choice([
        lambda: rng.randint(-2**63, 2**63), lambda: rng.uniform(-1e6, 1e6), lambda: [rng.random()],
        lambda: {"name": "coke"}, lambda: True, lambda: "x" * rng.choice((201, 5000, 100_000)),
        lambda: "\u0000\ud7ff\U0001F600" * rng.randint(70, 500),
    ])()


def _bad_num(rng: random.Random) -> Any:
    """A value no number argument accepts: NaN and infinities as JSON carries them (strings), other types."""
    return rng.choice([
        lambda: "NaN", lambda: "Infinity", lambda: "-Infinity", lambda: "1e999", lambda: "-1e999", lambda: "abc",
        lambda: [1.0, 2.0], lambda: {"value": 1.0}, lambda: "x" * 5000,
    ])()


def _garbage(rng: random.Random, depth: int = 0) -> Any:
    """Anything at all, nested (for fields that must not be there)."""
    if depth >= 3:
        return rng.random()
    return rng.choice([lambda: None, lambda: "NaN", lambda: rng.randint(-10, 10),
                       lambda: [_garbage(rng, depth + 1) for _ in range(rng.randint(0, 4))],
                       lambda: {f"k{i}": _garbage(rng, depth + 1) for i in range(rng.randint(0, 4))}])()


def invalid_call(rng: random.Random) -> tuple[str, dict[str, Any]]:
    """A call the server must reject before anything moves."""
    tool = rng.choice(TOOLS)
    if rng.randrange(8) == 0:                                 # an unknown field
        return tool, {f"bogus_{rng.randrange(100)}": _garbage(rng)}
    if tool == "move_to":
        choices = [{"target": _bad_str(rng)}, {"x": _bad_num(rng), "y": 0.0}, {"x": 0.0}, {"y": 1.0},
                   {"target": "table", "x": 1.0}, {"target": f"unicorn_{rng.randrange(1000)}"},
                   {"x": 1.0, "y": 1.0, "yaw": _bad_num(rng)}, {},
                   {"target": "table", "wait": rng.choice(("soon", 2, [True]))}]
    elif tool == "grasp":
        choices = [{"object": _bad_str(rng)}, {"object": "coke", "hand": _bad_str(rng)}, {"object": "unicorn"},
                   {"object": "coke", "hand": "third"}, {}]
    elif tool == "place":
        choices = [{"location": _bad_str(rng)}, {"location": "moon"}, {"location": "table", "hand": "foot"}, {}]
    elif tool == "look":
        choices = [{"width": rng.choice((0, 15, 1281, 10**9, -5))}, {"height": rng.choice((961, 0, "tall"))},
                   {"camera": rng.choice(("wrist", "", "x" * 200))}, {"width": _bad_num(rng)}]
    elif tool == "assess":
        choices = [{"tool": "look"}, {"tool": "grasp", "arguments": {"object": "unicorn"}},
                   {"tool": "grasp", "arguments": {"object": _bad_str(rng)}}, {"tool": _bad_str(rng)},
                   {"tool": "move_to", "arguments": {f"k{i}": i for i in range(50)}}]
    elif tool == "reset_scene":
        choices = [{"scene": rng.choice(list(HOSTILE_SPECS.values()))}, {"seed": rng.choice((-1, 2**40, "s"))},
                   {"scene": _bad_str(rng)}, {"scene": "coke on the moon"}]
    else:                                                     # query_scene, get_robot_state take no arguments
        choices = [{"verbose": True}, {"x": _garbage(rng)}]
    return tool, rng.choice(choices)


async def world(client: Client) -> dict[str, Any]:
    scene = (await client.call_tool("query_scene", {})).structured_content
    state = (await client.call_tool("get_robot_state", {})).structured_content
    return {"objects": {o["name"]: o["position"] for o in scene["objects"]}, "base": scene["robot"]["base"],
            "holding": scene["robot"]["holding"], "scene": scene["scene"], "q": state["position"]}


def differs(a: dict[str, Any], b: dict[str, Any]) -> bool:
    if a["scene"] != b["scene"] or a["holding"] != b["holding"] or a["objects"].keys() != b["objects"].keys():
        return True
    num = [(a["base"][k], b["base"][k]) for k in ("x", "y", "yaw")] + list(zip(a["q"], b["q"], strict=True))
    num += [(u, v) for n in a["objects"] for u, v in zip(a["objects"][n], b["objects"][n], strict=True)]
    return any(abs(u - v) > 1e-9 for u, v in num)


async def fuzz(server: Server, n: int, seed: int) -> dict[str, Any]:
    rng = random.Random(seed)
    accepted, protocol_errors, changes = 0, 0, 0
    t0 = time.perf_counter()
    async with connect(server.url) as client:
        before = await world(client)
        for i in range(n):
            tool, args = invalid_call(rng)
            try:
                r = await client.call_tool(tool, args)
                if not r.is_error:
                    accepted += 1
                    print(f"  accepted: {tool} {json.dumps(args)[:120]}", file=sys.stderr)
            except Exception as exc:  # a JSON-RPC error where an error result was due
                protocol_errors += 1
                print(f"  protocol error: {tool} {json.dumps(args)[:120]}: {exc}", file=sys.stderr)
            if i % 1000 == 999:
                now = await world(client)
                changes += differs(before, now)
                before = now
        after = await world(client)
        changes += differs(before, after)
    return {"calls": n, "crashes": 0 if server.alive() else 1, "protocol_errors": protocol_errors,
            "accepted": accepted, "state_changes": changes, "wall_s": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------------------------ look


async def look_memory(server: Server, n: int, seed: int) -> dict[str, Any]:
    rng = random.Random(seed)
    errors = 0
    async with connect(server.url) as client:
        await client.call_tool("look", {"width": 320, "height": 240})
        rss0 = server.rss_mb
        t0 = time.perf_counter()
        for _ in range(n):
            r = await client.call_tool("look", {"width": rng.randint(16, 1280), "height": rng.randint(16, 960)})
            errors += bool(r.is_error)
        wall = time.perf_counter() - t0
    return {"calls": n, "errors": errors, "rss_after_first_mb": rss0, "rss_after_mb": server.rss_mb,
            "growth_mb": server.rss_mb - rss0, "ms_per_look": 1e3 * wall / max(n, 1)}


# ----------------------------------------------------------------------------------------------------- hostile specs


async def hostile_specs(server: Server) -> list[dict[str, Any]]:
    rows = []
    async with connect(server.url) as client:
        for label, spec in HOSTILE_SPECS.items():
            before = await world(client)
            t0 = time.perf_counter()
            r = await client.call_tool("reset_scene", {"scene": spec})
            ms = (time.perf_counter() - t0) * 1e3
            after = await world(client)
            message = (r.structured_content or {}).get("message", "")
            rows.append({"spec": label, "refused": bool(r.is_error), "ms": ms, "changed": differs(before, after),
                         "error": (r.structured_content or {}).get("error"), "message": message[:90]})
    return rows


# ---------------------------------------------------------------------------------------------------- HTTP clients


async def http_clients(server: Server, clients: int, duration_s: float, seed: int) -> dict[str, Any]:
    latencies: list[float] = []
    errors = {"protocol": 0, "unexpected_error_result": 0}
    calls = 0
    rss0 = server.rss_mb
    stop_at = time.monotonic() + duration_s

    async def one(k: int) -> None:
        nonlocal calls
        rng = random.Random(seed * 1000 + k)
        async with connect(server.url) as client:
            while time.monotonic() < stop_at:
                roll = rng.random()
                if roll < 0.45:
                    tool, args, expect_error = "query_scene", {}, False
                elif roll < 0.75:
                    tool, args, expect_error = "get_robot_state", {}, False
                elif roll < 0.8:
                    tool, args, expect_error = "look", {"width": 64, "height": 48, "wait": True}, False
                else:
                    (tool, args), expect_error = invalid_call(rng), True
                t0 = time.perf_counter()
                try:
                    r = await client.call_tool(tool, args)
                except Exception:
                    errors["protocol"] += 1
                    continue
                latencies.append(time.perf_counter() - t0)
                calls += 1
                if bool(r.is_error) != expect_error and not expect_error:
                    errors["unexpected_error_result"] += 1

    async with anyio.create_task_group() as tg:
        for k in range(clients):
            tg.start_soon(one, k)
    latencies.sort()
    q = (lambda p: 1e3 * latencies[min(len(latencies) - 1, int(p * len(latencies)))]) if latencies else (
        lambda p: math.nan)
    return {"clients": clients, "duration_s": duration_s, "calls": calls, **errors, "p50_ms": q(0.50),
            "p99_ms": q(0.99), "rss_before_mb": rss0, "rss_after_mb": server.rss_mb,
            "growth_mb": server.rss_mb - rss0, "alive": server.alive()}


# ---------------------------------------------------------------------------------------------------- MCAP size


async def coke_episode(server: Server) -> dict[str, Any]:
    async with connect(server.url) as client:
        ok = True
        for tool, args in (("move_to", {"target": "table"}), ("grasp", {"object": "coke"}),
                           ("move_to", {"target": "user"}), ("place", {"location": "user"})):
            r = await client.call_tool(tool, args)
            ok &= not r.is_error
        sim_s = (await client.call_tool("query_scene", {})).structured_content["sim_time_s"]
    return {"succeeded": ok, "sim_s": sim_s}


def log_bytes(log_dir: Path) -> int:
    return sum(p.stat().st_size for p in log_dir.glob("*.mcap"))


# ------------------------------------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small counts: check the script, not the server")
    p.add_argument("--fuzz", type=int, default=10_000, help="fuzzed invalid calls (default 10,000)")
    p.add_argument("--looks", type=int, default=500, help="look calls of random sizes (default 500)")
    p.add_argument("--clients", type=int, default=16, help="concurrent HTTP clients (default 16)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of the HTTP soak (default 60)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.quick:
        a.fuzz, a.looks, a.clients, a.duration = 300, 20, 4, 5.0
    report: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="ctm-soak-") as tmp:
        server = start_server(Path(tmp) / "soak")
        try:
            print(f"server pid {server.proc.pid} at {server.url}; RSS {server.rss_mb:.0f} MB at start")
            report["fuzz"] = f = anyio.run(fuzz, server, a.fuzz, a.seed)
            print(f"\n1. {f['calls']:,} fuzzed invalid calls in {f['wall_s']:.1f} s: crashes {f['crashes']}, "
                  f"protocol errors {f['protocol_errors']}, accepted {f['accepted']}, state changes "
                  f"{f['state_changes']}")
            report["look"] = m = anyio.run(look_memory, server, a.looks, a.seed)
            print(f"2. {m['calls']} look calls of random sizes ({m['ms_per_look']:.0f} ms each, {m['errors']} errors): "
                  f"RSS {m['rss_after_first_mb']:.0f} MB after the first, {m['rss_after_mb']:.0f} MB after; growth "
                  f"{m['growth_mb']:+.1f} MB (target < 100 MB)")
            report["specs"] = rows = anyio.run(hostile_specs, server)
            print("3. hostile scene specs (time to refusal; the world unchanged):")
            for r in rows:
                print(f"   {r['spec']:<24} {'refused' if r['refused'] else 'ACCEPTED'} in {r['ms']:7.1f} ms, "
                      f"{'CHANGED' if r['changed'] else 'unchanged'}: {r['error']}: {r['message']}")
            report["http"] = h = anyio.run(http_clients, server, a.clients, a.duration, a.seed)
            print(f"4. {h['clients']} HTTP clients for {h['duration_s']:.0f} s: {h['calls']:,} calls, protocol errors "
                  f"{h['protocol']}, unexpected error results {h['unexpected_error_result']}, p50 {h['p50_ms']:.1f} ms, "
                  f"p99 {h['p99_ms']:.1f} ms, RSS {h['rss_before_mb']:.0f} -> {h['rss_after_mb']:.0f} MB "
                  f"({h['growth_mb']:+.1f}); server {'alive' if h['alive'] else 'DEAD'}")
        finally:
            server.stop()
        episode_server = start_server(Path(tmp) / "episode")
        try:
            e = anyio.run(coke_episode, episode_server)
        finally:
            episode_server.stop()
        e["mcap_bytes"] = log_bytes(episode_server.log_dir)
        report["episode"] = e
        print(f"5. MCAP bytes for one coke episode ({e['sim_s']:.1f} s of sim time, "
              f"{'succeeded' if e['succeeded'] else 'FAILED'}): {e['mcap_bytes'] / 1e6:.2f} MB")
    bad = (report["fuzz"]["crashes"] + report["fuzz"]["protocol_errors"] + report["fuzz"]["accepted"]
           + report["fuzz"]["state_changes"] + report["http"]["protocol"] + (not report["http"]["alive"])
           + sum(not r["refused"] or r["changed"] for r in report["specs"]))
    print(f"\n{'PASS' if bad == 0 else 'FAIL'}: {bad} problems")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
