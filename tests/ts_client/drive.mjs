// Drive ctm-mcp-server with the official MCP TypeScript SDK client and print what came back, as one JSON object on
// stdout (tests/server/test_ts_client.py reads it and asserts on it).
//
//   node drive.mjs stdio COMMAND [ARGS...]   # spawn the server over stdio (StdioClientTransport)
//   node drive.mjs http URL                  # connect to a running server (StreamableHTTPClientTransport)
//
// The scenario: tools/list (the SDK compiles each tool's outputSchema into a validator here), the coke task
// (move_to table, grasp coke, move_to user, place user), then calls that fail: an unknown object, non-finite numbers,
// a call the gate refuses, and a motion while the emergency stop is latched. Every call goes through
// Client.callTool, which checks the structured content of every result, error results included, against the
// tool's outputSchema and throws (MCP error -32602) when it does not match; a thrown error is recorded as "threw",
// not raised, so one bad result does not hide the others.

import { Client } from '@modelcontextprotocol/sdk/client/index.js';
import { StdioClientTransport } from '@modelcontextprotocol/sdk/client/stdio.js';
import { StreamableHTTPClientTransport } from '@modelcontextprotocol/sdk/client/streamableHttp.js';
import { AjvJsonSchemaValidator } from '@modelcontextprotocol/sdk/validation/ajv';

const CALL_OPTIONS = { timeout: 300_000, resetTimeoutOnProgress: true };

// The scene test_gate.py uses: the coke at the back of the table, where no hand reaches from the table's stand.
const OUT_OF_REACH_SCENE = 'coke on table at back, pepsi on table';

function textOf(result) {
  return (result.content ?? []).filter((c) => c.type === 'text').map((c) => c.text).join('\n');
}

async function call(client, steps, name, tool, args) {
  const step = { name, tool, args: JSON.parse(JSON.stringify(args)), threw: null };
  let progress = 0;
  try {
    const result = await client.callTool({ name: tool, arguments: args }, undefined, {
      ...CALL_OPTIONS,
      onprogress: () => { progress += 1; },
    });
    step.isError = Boolean(result.isError);
    step.structuredContent = result.structuredContent ?? null;
    step.text = textOf(result);
    step.contentTypes = (result.content ?? []).map((c) => c.type);
  } catch (err) {
    step.threw = { message: String(err?.message ?? err), code: err?.code ?? null };
  }
  step.progress = progress;
  steps.push(step);
  return step;
}

// A tools/call sent as raw JSON text over HTTP, for what no JavaScript value can be: the number 1e400 (a JSON number
// too large for a double; JSON.stringify turns NaN and Infinity into null). The result is checked with the SDK's own
// validator (the one Client.callTool uses) against the listed outputSchema.
async function rawHttpCall(url, transport, tools, name, tool, argsJson) {
  const step = { name, tool, args: argsJson, threw: null, raw: true };
  try {
    const body = `{"jsonrpc":"2.0","id":"raw-1","method":"tools/call","params":{"name":"${tool}","arguments":${argsJson}}}`;
    const headers = { 'content-type': 'application/json', accept: 'application/json, text/event-stream' };
    if (transport.sessionId) headers['mcp-session-id'] = transport.sessionId;
    if (transport.protocolVersion) headers['mcp-protocol-version'] = transport.protocolVersion;
    const response = await fetch(url, { method: 'POST', headers, body });
    const text = await response.text();
    step.httpStatus = response.status;
    const payloads = response.headers.get('content-type')?.includes('text/event-stream')
      ? text.split('\n').filter((l) => l.startsWith('data:')).map((l) => JSON.parse(l.slice(5)))
      : [JSON.parse(text)];
    const message = payloads.find((m) => m.id === 'raw-1');
    if (message.error) throw Object.assign(new Error(message.error.message), { code: message.error.code });
    const result = message.result;
    const schema = tools.find((t) => t.name === tool).outputSchema;
    const verdict = new AjvJsonSchemaValidator().getValidator(schema)(result.structuredContent);
    step.schemaValid = verdict.valid;
    step.schemaError = verdict.errorMessage ?? null;
    step.isError = Boolean(result.isError);
    step.structuredContent = result.structuredContent ?? null;
    step.text = textOf(result);
  } catch (err) {
    step.threw = { message: String(err?.message ?? err), code: err?.code ?? null };
  }
  return step;
}

async function main() {
  const [mode, ...rest] = process.argv.slice(2);
  let transport;
  if (mode === 'stdio') {
    const [command, ...args] = rest;
    transport = new StdioClientTransport({ command, args, env: { ...process.env }, stderr: 'inherit' });
  } else if (mode === 'http') {
    transport = new StreamableHTTPClientTransport(new URL(rest[0]));
  } else {
    throw new Error('usage: node drive.mjs stdio COMMAND [ARGS...] | http URL');
  }

  const client = new Client({ name: 'ctm-mcp-ts-test', version: '0.0.0' });
  const out = { transport: mode, steps: [] };
  const steps = out.steps;
  await client.connect(transport);
  try {
    out.serverVersion = client.getServerVersion();
    const { tools } = await client.listTools(); // caches one output validator per tool
    out.tools = tools.map((t) => ({
      name: t.name,
      outputType: t.outputSchema?.type ?? null,
      outputAnyOf: (t.outputSchema?.anyOf ?? []).map((s) => s.title ?? null),
    }));

    // The coke task, as examples/coke_task.py runs it.
    await call(client, steps, 'scene_before', 'query_scene', {});
    await call(client, steps, 'task_move_table', 'move_to', { target: 'table' });
    await call(client, steps, 'task_grasp_coke', 'grasp', { object: 'coke' });
    await call(client, steps, 'task_move_user', 'move_to', { target: 'user' });
    await call(client, steps, 'task_place_user', 'place', { location: 'user' });
    await call(client, steps, 'scene_after', 'query_scene', {});

    // Calls that fail, each an isError result.
    await call(client, steps, 'unknown_object', 'grasp', { object: 'unicorn' });
    await call(client, steps, 'nan_number', 'move_to', { x: NaN, y: 0 }); // sent as {"x": null, "y": 0}
    await call(client, steps, 'nan_string', 'move_to', { x: 'NaN', y: 0 });
    await call(client, steps, 'infinity_string', 'move_to', { x: 1.0, y: '-Infinity' });
    if (mode === 'http') steps.push(await rawHttpCall(rest[0], transport, tools, 'huge_number_raw', 'move_to',
                                                      '{"x":1e400,"y":0}'));

    // The precondition checks refuse a grasp out of reach before the gate is asked (nothing moves).
    await call(client, steps, 'gate_reset', 'reset_scene', { scene: OUT_OF_REACH_SCENE, seed: 0 });
    await call(client, steps, 'gate_move_table', 'move_to', { target: 'table' });
    await call(client, steps, 'checks_refusal', 'grasp', { object: 'coke', hand: 'left' });

    // The latched emergency stop.
    await call(client, steps, 'estop_stop', 'stop', {});
    await call(client, steps, 'estop_latched', 'move_to', { target: 'user' });
    await call(client, steps, 'estop_resume', 'resume', {});
    await call(client, steps, 'after_resume', 'query_scene', {});
  } finally {
    await client.close();
  }
  process.stdout.write(JSON.stringify(out) + '\n');
}

main().catch((err) => {
  process.stderr.write(`drive.mjs: ${err?.stack ?? err}\n`);
  process.exit(1);
});
