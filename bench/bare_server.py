"""A bare ``MCPServer`` for ``bench/bench_mcp.py``: the same payloads as our server, none of its work.

    python bench/bare_server.py PAYLOADS.json            # plain tools, no outputSchema
    python bench/bare_server.py PAYLOADS.json --schema   # the same outputSchema as ours (validated like ours)

``PAYLOADS.json`` holds what our server answered once (``bench_mcp.py`` captures it): for ``query_scene``,
``get_robot_state`` and the refused ``move_to``, the text block and the structured content; the server's name, title
and version, so that the ``_meta`` the SDK stamps on every result is the same size too. Each tool builds a fresh
``CallToolResult`` from them per call and does nothing else: no robot, no thread hop, no log, no report models. It
logs at WARNING, as ours does by default.

* ``query_scene``, ``get_robot_state``: the captured result (``--schema``: with our output model in the tool's
  ``FuncMetadata`` and our listed ``outputSchema`` (:func:`~ctm_mcp.schemas.tools.output_schema`), as our server
  builds it, so it publishes the same schema, the SDK re-validates the structured content against the model on the
  server and the client checks it with jsonschema, as for ours);
* ``grasp(object: str, hand: str = "auto")``: a typed argument, so ``{"object": 1}`` fails the SDK's argument
  validation (the SDK's own error result: text only);
* ``move_to(target: str)``: returns the captured ``estop_latched`` error result (``isError``), same size as ours;
* ``echo(text: str) -> str``: a tiny payload, for the SDK's floor.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from mcp.server.mcpserver import MCPServer
from mcp.server.mcpserver.tools import Tool
from mcp.server.mcpserver.utilities.func_metadata import FuncMetadata
from mcp_types import CallToolResult, TextContent


def _result(p: dict[str, Any]) -> CallToolResult:
    return CallToolResult(content=[TextContent(type="text", text=p["text"])], structured_content=p["structured"],
                          is_error=bool(p.get("is_error")))


def build(payloads: dict[str, Any], schema: bool) -> MCPServer:
    info = payloads.get("server", {})
    scene, state, refused = payloads["query_scene"], payloads["get_robot_state"], payloads["refused"]

    async def query_scene() -> CallToolResult:
        return _result(scene)

    async def get_robot_state() -> CallToolResult:
        return _result(state)

    async def grasp(object: str, hand: str = "auto") -> CallToolResult:  # noqa: A002 - our tool's argument name
        return _result(refused)  # never reached by the benchmark: {"object": 1} fails validation first

    async def move_to(target: str) -> CallToolResult:
        return _result(refused)

    async def echo(text: str) -> str:
        return text

    tools = [Tool.from_function(fn) for fn in (query_scene, get_robot_state, grasp, move_to, echo)]
    if schema:
        # Our output models ("the report or a ToolFailure"), published and validated as our server does: the SDK
        # would wrap a union return annotation as {"result": ...}, so the metadata is set as ours sets it.
        from ctm_mcp.schemas.tools import TOOL_OUTPUTS, output_schema

        for tool in tools[:2]:
            tool.fn_metadata = FuncMetadata(arg_model=tool.fn_metadata.arg_model,
                                            output_model=TOOL_OUTPUTS[tool.name],
                                            output_schema=output_schema(tool.name))
    # WARNING, as ours runs by default: at the SDK's INFO every rejected call would log a line to stderr.
    return MCPServer(info.get("name", "bare"), title=info.get("title"), version=info.get("version", ""), tools=tools,
                     log_level="WARNING")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("payloads", type=Path)
    parser.add_argument("--schema", action="store_true", help="publish (and validate) our outputSchema")
    args = parser.parse_args()
    build(json.loads(args.payloads.read_text()), args.schema).run("stdio")


if __name__ == "__main__":
    main()
