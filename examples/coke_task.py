"""Bring the user a coke: an MCP client that starts ``ctm-mcp-server --sim`` over stdio and runs the SayCan-style
plan query_scene -> move_to table -> grasp coke -> move_to user -> place user, printing each step.

    python examples/coke_task.py                 # the default kitchen
    python examples/coke_task.py --log-dir runs  # where the server writes its MCAP log

It uses nothing but the official MCP Python SDK's client, as any MCP host would.
"""

from __future__ import annotations

import argparse
import sys

import anyio
from mcp import Client
from mcp.client.stdio import StdioServerParameters

PLAN = [
    ("move_to", {"target": "table"}),
    ("grasp", {"object": "coke"}),
    ("move_to", {"target": "user"}),
    ("place", {"location": "user"}),
]


def _text(result) -> str:
    """The first line of the result's text (the sentence; the JSON that follows says the same)."""
    text = next((c.text for c in result.content if getattr(c, "type", "") == "text"), "")
    return text.split("\n", 1)[0]


async def run(log_dir: str) -> int:
    server = StdioServerParameters(command=sys.executable,
                                   args=["-m", "ctm_mcp.server.cli", "--sim", "--log-dir", log_dir])
    async with Client(server, read_timeout_seconds=300) as client:
        tools = await client.list_tools()
        print(f"connected: {len(tools.tools)} tools ({', '.join(t.name for t in tools.tools)})")

        scene = await client.call_tool("query_scene", {})
        print(f"query_scene: {_text(scene)}")
        coke = next(o for o in scene.structured_content["objects"] if o["name"] == "coke")
        print(f"  the coke is on the {coke['location']} at {coke['position']}")

        for tool, arguments in PLAN:
            shown: set[str] = set()

            async def progress(done: float, total: float | None, message: str | None, tool: str = tool,
                               shown: set[str] = shown) -> None:
                if message and message not in shown:  # one line per phase of the motion
                    shown.add(message)
                    print(f"  {tool} {100 * done:3.0f}%  {message}")

            result = await client.call_tool(tool, arguments, progress_callback=progress)
            print(f"{tool} {arguments}: {'FAILED ' if result.is_error else ''}{_text(result)}")
            if result.is_error:
                return 1

        scene = await client.call_tool("query_scene", {})
        coke = next(o for o in scene.structured_content["objects"] if o["name"] == "coke")
        print(f"done: the coke is on the {coke['location']}")
        log = await client.read_resource("log://current")
        print(f"session log: {log.contents[0].text}")
        return 0 if coke["location"] == "user" else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--log-dir", default="runs", help="where the server writes its MCAP log (default runs)")
    return anyio.run(run, parser.parse_args().log_dir)


if __name__ == "__main__":
    raise SystemExit(main())
