// The round trip of bench/bench_mcp.py, driven by the official MCP TypeScript SDK's Client instead of the Python
// SDK's (bench/bench_mcp.py --client ts runs this and prints the table). Not a test.
//
//   node bench_round_trip.mjs PYTHON BARE_SERVER_PY TMPDIR ROUNDS WARMUP [--no-schema]
//
// Spawns our server (PYTHON -m ctm_mcp.server.cli --sim --gate off, its log under TMPDIR) over stdio, latches its
// e-stop, captures what it answers to query_scene, get_robot_state and move_to (refused: estop_latched) into
// TMPDIR/payloads.json, then spawns the bare servers on those payloads (BARE_SERVER_PY PAYLOADS [--schema]), checks
// that every server answers the same, and times ROUNDS rounds (after WARMUP) of every call on every server, the
// servers' order rotated each round. Client.callTool checks each result's structured content against the tool's
// listed outputSchema with the SDK's compiled (ajv) validator, as any TS client does. Prints one JSON object:
// {"times": {label: {server: [ms, ...]}}, "sizes": {label: {server: bytes}}, "sdk": version}.

import { readFileSync, writeFileSync } from 'node:fs';
import path from 'node:path';
import { Client } from '@modelcontextprotocol/sdk/client/index.js';
import { StdioClientTransport } from '@modelcontextprotocol/sdk/client/stdio.js';

const [python, bareServer, tmp, roundsArg, warmupArg, ...flags] = process.argv.slice(2);
const rounds = Number(roundsArg);
const warmup = Number(warmupArg);
const withSchema = !flags.includes('--no-schema');

const CALLS = [
  ['query_scene', 'query_scene', {}, ['ours', 'bare', 'bare+schema']],
  ['get_robot_state', 'get_robot_state', {}, ['ours', 'bare', 'bare+schema']],
  ['invalid (grasp object=1)', 'grasp', { object: 1 }, ['ours', 'bare']],
  ['refused (move_to, e-stop)', 'move_to', { target: 'table' }, ['ours', 'bare']],
  ['echo (tiny payload)', 'echo', { text: 'ping' }, ['bare']],
];

function env() {
  const e = { ...process.env };
  delete e.CTM_MCP_AUTH_TOKEN;
  e.MUJOCO_GL = e.MUJOCO_GL ?? 'egl';
  return e;
}

async function connect(command, args) {
  const client = new Client({ name: 'ctm-mcp-bench', version: '0.0.0' });
  await client.connect(new StdioClientTransport({ command, args, env: env(), stderr: 'ignore' }));
  await client.listTools(); // the output schemas, compiled by the client before anything is timed
  return client;
}

function textOf(result) {
  return (result.content ?? []).filter((c) => c.type === 'text').map((c) => c.text).join('');
}

function payload(result) {
  return { text: textOf(result), structured: result.structuredContent ?? null, is_error: Boolean(result.isError) };
}

const clients = {};
clients.ours = await connect(python, ['-m', 'ctm_mcp.server.cli', '--sim', '--gate', 'off',
                                      '--log-dir', path.join(tmp, 'runs')]);
await clients.ours.callTool({ name: 'stop', arguments: {} });
const info = clients.ours.getServerVersion() ?? {};
const payloads = { server: { name: info.name, title: info.title ?? null, version: info.version } };
for (const [key, tool, args] of [['query_scene', 'query_scene', {}], ['get_robot_state', 'get_robot_state', {}],
                                 ['refused', 'move_to', { target: 'table' }]]) {
  payloads[key] = payload(await clients.ours.callTool({ name: tool, arguments: args }));
}
if (payloads.refused.structured?.error !== 'estop_latched') {
  throw new Error(`unexpected answer from our server: ${JSON.stringify(payloads.refused).slice(0, 500)}`);
}
const payloadFile = path.join(tmp, 'payloads-ts.json');
writeFileSync(payloadFile, JSON.stringify(payloads));
clients.bare = await connect(python, [bareServer, payloadFile]);
if (withSchema) clients['bare+schema'] = await connect(python, [bareServer, payloadFile, '--schema']);
const calls = CALLS.map(([label, tool, args, servers]) => [label, tool, args, servers.filter((s) => s in clients)]);

const sizes = {};
for (const [label, tool, args, servers] of calls) {
  sizes[label] = {};
  let first = null;
  for (const s of servers) {
    const r = await clients[s].callTool({ name: tool, arguments: args });
    sizes[label][s] = JSON.stringify(r).length;
    const got = JSON.stringify(payload(r));
    if (first === null) first = got;
    else if (tool !== 'grasp' && got !== first) throw new Error(`${label}: ${s} does not return what ours does`);
  }
}

const times = Object.fromEntries(calls.map(([label, , , servers]) => [label, Object.fromEntries(servers.map((s) => [s, []]))]));
for (let rnd = 0; rnd < warmup + rounds; rnd += 1) {
  for (const [label, tool, args, servers] of calls) {
    const k = rnd % servers.length;
    for (const s of [...servers.slice(k), ...servers.slice(0, k)]) {
      const t = process.hrtime.bigint();
      await clients[s].callTool({ name: tool, arguments: args });
      const ms = Number(process.hrtime.bigint() - t) / 1e6;
      if (rnd >= warmup) times[label][s].push(ms);
    }
  }
}
for (const c of Object.values(clients)) await c.close();
const sdk = JSON.parse(readFileSync(new URL('./node_modules/@modelcontextprotocol/sdk/package.json', import.meta.url))).version;
process.stdout.write(JSON.stringify({ times, sizes, sdk }));
