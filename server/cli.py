"""``ctm-mcp-server``: serve the simulated kitchen robot over MCP (stdio or streamable HTTP).

    ctm-mcp-server --sim                                   # stdio, the default kitchen
    ctm-mcp-server --sim --http                            # http://127.0.0.1:8765/mcp
    ctm-mcp-server --sim --http --host 0.0.0.0 --allowed-host robot.local --auth-token-file ~/.ctm-mcp-token

A problem at start-up (bad flag or config file, missing model files, bad scene spec, port in use) ends with one
line on stderr and a non-zero exit status: 2 for a usage or configuration error, 1 for anything else. On stdio
nothing but the protocol goes to stdout; logs go to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from ctm_mcp.server.config import (ALLOWED_HOSTS_ENV, AUTH_TOKEN_ENV, DEFAULT_HOST, DEFAULT_PORT, ENDPOINT, ConfigError,
                                   is_loopback, load_config)
from ctm_mcp.server.gate import GATE_MODES, GateUnavailableError, make_gate

PROG = "ctm-mcp-server"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Serve a simulated Unitree G1 humanoid in a MuJoCo kitchen as an MCP server: tools query_scene, "
        "move_to, grasp, place, look, get_robot_state, stop, resume, reset_scene; every session is logged to an "
        "MCAP file.",
        epilog=f"Flags override the --config file; {AUTH_TOKEN_ENV} sets the token when --auth-token is not given, "
        f"{ALLOWED_HOSTS_ENV} (comma-separated) the allowed hosts when --allowed-host is not. "
        "Exit status: 0 after a clean shutdown, 2 for a usage or configuration error, 1 when the server cannot "
        "start (missing model files, port in use, unwritable log directory).",
    )
    # Every default is None here, so that a flag that was not given does not override the config file.
    p.add_argument("--sim", action="store_true", default=None,
                   help="serve the simulated kitchen (the only robot backend, so also the default)")
    p.add_argument("--http", action="store_true", default=None,
                   help=f"serve streamable HTTP at http://HOST:PORT{ENDPOINT} instead of stdio")
    p.add_argument("--host", default=None, help=f"HTTP bind address (default {DEFAULT_HOST}); anything but a loopback "
                   "address needs a bearer token (--auth-token-file or --auth-token)")
    p.add_argument("--port", type=int, default=None, help=f"HTTP port (default {DEFAULT_PORT}; 0 picks a free one)")
    p.add_argument("--allowed-host", dest="allowed_hosts", action="append", default=None, metavar="NAME",
                   help="a Host header value clients may use besides the loopback names (repeatable; e.g. the "
                   "machine's name or address when binding 0.0.0.0; NAME:PORT to pin the port)")
    p.add_argument("--auth-token", default=None, metavar="TOKEN",
                   help=f"bearer token every HTTP request must carry (or set {AUTH_TOKEN_ENV}); at least 16 "
                   "characters. Other local users can read it in the process list: prefer --auth-token-file")
    p.add_argument("--auth-token-file", type=Path, default=None, metavar="PATH",
                   help="read the bearer token from the first line of PATH (instead of --auth-token)")
    p.add_argument("--require-auth", action="store_true", default=None,
                   help="require the bearer token even on a loopback address")
    p.add_argument("--scene", default=None, metavar="SPEC",
                   help="the kitchen to build, e.g. 'coke on table, sponge on far counter, robot at user' "
                   "(default: coke and pepsi on the table, a sponge on the far counter, an apple on the close counter)")
    p.add_argument("--seed", type=int, default=None, metavar="N", help="seed of the object placement (default 0)")
    p.add_argument("--base", choices=("planar", "floating"), default=None,
                   help="the robot's body: planar (default; the pelvis rides an actuated x, y, yaw base) or floating "
                        "(a free pelvis, standing on the whole-body QP and walking on the pretrained policy)")
    p.add_argument("--log-dir", type=Path, default=None, metavar="DIR",
                   help="directory for the session's MCAP log, session-<time>-<pid>.mcap (default ./runs)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="a TOML (.toml) or JSON file with the same settings as the flags (e.g. log-dir = \"runs\")")
    p.add_argument("--gate", choices=GATE_MODES, default=None,
                   help="the thinking layer's gate on motions: on (default: the trained CTM decides before each "
                        "move_to, grasp and place and refuses calls it predicts will fail), shadow (decide and log, "
                        "but always execute: measures the gate against reality), off (no gate)")
    p.add_argument("--gate-weights", type=Path, default=None, metavar="FILE",
                   help="CTM weights file (default: the weights that ship in the package)")
    p.add_argument("--gamma", type=float, default=None, metavar="G",
                   help="certainty a predicted success needs to execute (default: the weights' own γ, chosen on their "
                        "validation split by ctm-mcp-train; the paper's is 0.45)")
    p.add_argument("--gate-deadline-ms", type=float, default=None, metavar="MS",
                   help="wall-clock deadline of one gate decision; on expiry it decides from the last completed "
                        "slab of this call (safe pass), or refuses with reason timeout if none completed (default "
                        "300)")
    p.add_argument("--joint-state-hz", type=float, default=None, metavar="HZ",
                   help="rate of /robot/joint_states in sim time while anything moves (default 100, at least 50)")
    p.add_argument("--log-max-mb", type=float, default=None, metavar="MB",
                   help="size cap of one log file: past it the file is finalised and session-...-partN.mcap "
                        "started, the session metadata repeated (default 256; 0: no cap)")
    p.add_argument("--log-total-mb", type=float, default=None, metavar="MB",
                   help="cap on all parts of the log together: past it joint states, object poses and camera "
                        "frames stop, calls, gate decisions and end-of-job samples are still logged (default "
                        "4096; 0: no cap)")
    p.add_argument("--log-idle-hz", type=float, default=None, metavar="HZ",
                   help="rate of joint states and object poses in sim time while the robot is still (default 5; "
                        "0: the full rate)")
    p.add_argument("--log-writer", default=None, choices=["process", "thread"],
                   help="encode and write the session log in a writer process beside the server, off the control "
                        "loop (default), or on a thread of the server's own process")
    p.add_argument("--foxglove-port", type=int, default=None, metavar="PORT",
                   help="also stream the session log's topics (3D scene, robot links, joint states, camera, calls, "
                        "gate decisions) live to Foxglove over its WebSocket protocol on PORT (0 picks a free one); "
                        "off by default")
    p.add_argument("--foxglove-host", default=None, metavar="HOST",
                   help=f"bind address of the Foxglove WebSocket server (default {DEFAULT_HOST}); it has no "
                        "authentication, so anything but a loopback address lets anyone who can reach it watch")
    p.add_argument("--log-level", default=None, choices=["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"],
                   type=str.upper, help="stderr log level (default WARNING)")
    return p


def _fail(message: str, status: int) -> int:
    text = " ".join(str(message).split())  # one line, whatever the exception said
    print(f"{PROG}: error: {text}", file=sys.stderr, flush=True)
    return status


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """While building the robot, anything written to fd 1 (C libraries included) goes to stderr, not the wire."""
    sys.stdout.flush()
    saved_fd = os.dup(1)
    saved = sys.stdout
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    try:
        yield
    finally:
        sys.stdout = saved
        os.dup2(saved_fd, 1)
        os.close(saved_fd)


def _configure_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def body_gate_warning(base: str | None, gate: str | None, gate_weights: Any) -> str | None:
    """What a user of ``--base floating`` with the shipped gate on must know, or None: those weights were trained on
    the planar body, and on the floating body's gold plans they would refuse 122 of the 376 calls that succeed
    (docs/eval/floating-oracle-shadow.md)."""
    if base != "floating" or (gate or "on") != "on" or gate_weights is not None:
        return None
    return ("the shipped gate was trained on the planar body: on the floating body it refuses about a third of the "
            "calls that would succeed; --gate shadow logs its verdicts without refusing, --gate-weights takes a gate "
            "trained on the floating body (ctm-mcp-datagen --base floating, then ctm-mcp-train)")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides: dict[str, Any] = {k: v for k, v in vars(args).items() if k != "config" and v is not None}
    try:
        config = load_config(args.config, overrides)
        config.check()
        gate = make_gate(config.gate, config.gate_weights, config.gamma,
                         None if config.gate_deadline_ms is None else config.gate_deadline_ms / 1000.0)
    except (ConfigError, GateUnavailableError) as exc:
        return _fail(str(exc), 2)
    _configure_logging(config.log_level)
    if (warning := body_gate_warning(config.base, config.gate, config.gate_weights)) is not None:
        logging.getLogger(__name__).warning(warning)

    from ctm_mcp.server.http import StartupError, bind

    sock = None
    if config.http:
        try:
            sock = bind(config.host, config.port)
        except StartupError as exc:
            return _fail(str(exc), 1)
    live = None
    if config.foxglove_port is not None:
        from ctm_mcp.server.foxglove_live import FoxgloveLive, FoxgloveStartError

        try:
            live = FoxgloveLive.start(config.foxglove_host, config.foxglove_port)
        except FoxgloveStartError as exc:
            if sock is not None:
                sock.close()
            return _fail(str(exc), 1)
    try:
        return _run(config, gate, sock, live)
    except KeyboardInterrupt:  # interrupted while starting
        return 130
    except Exception as exc:  # a bug: still one line (the traceback is logged at DEBUG)
        logging.getLogger(__name__).debug("unexpected error", exc_info=True)
        return _fail(f"internal error: {type(exc).__name__}: {exc} (--log-level DEBUG shows the traceback)", 1)
    finally:
        if sock is not None:
            sock.close()
        if live is not None:
            live.close()


#: After a SIGINT, the stdio server exits within this long whatever it was doing (the log is finalised first).
INTERRUPT_GRACE_S = 10.0


def _interrupt(signum: int, frame: Any) -> None:
    """SIGINT on the stdio server: ``KeyboardInterrupt``, which unwinds to :func:`_run` (the session closed, then
    ``os._exit(130)``), and a daemon timer that exits with 130 after :data:`INTERRUPT_GRACE_S` in case the
    interrupt landed where the event loop's shutdown then waits for the thread blocked reading stdin (a test saw the
    server still running 30 s after a SIGINT, once in a full suite)."""
    timer = threading.Timer(INTERRUPT_GRACE_S, _exit_now, args=(130,))
    timer.daemon = True
    timer.start()
    raise KeyboardInterrupt


def _exit_now(status: int) -> None:
    sys.stderr.flush()
    os._exit(status)


def _run(config: Any, gate: Any, sock: Any, live: Any = None) -> int:
    import anyio

    from ctm_mcp.robot import ModelNotFoundError, RobotError
    from ctm_mcp.robot.scene_spec import SceneSpecError
    from ctm_mcp.server.app import build_server
    from ctm_mcp.server.mcap_log import install_signal_handlers
    from ctm_mcp.server.session import RobotSession

    transport = "http" if config.http else "stdio"
    try:
        with _stdout_to_stderr():
            session = RobotSession.open(scene=config.scene, seed=config.seed, base=config.base,
                                        log_dir=config.log_dir, gate=gate,
                                        extra_metadata={"transport": transport},
                                        joint_state_hz=config.joint_state_hz,
                                        log_options={"max_file_mb": config.log_max_mb,
                                                     "max_total_mb": config.log_total_mb,
                                                     "idle_hz": config.log_idle_hz,
                                                     "writer": config.log_writer},
                                        log_sinks=[live.on_message] if live is not None else None)
    except SceneSpecError as exc:
        return _fail(f"bad --scene: {exc}", 2)
    except ModelNotFoundError as exc:
        return _fail(f"robot model files not found: {exc}", 1)
    except RobotError as exc:
        return _fail(f"the scene could not be built: {exc}", 1)
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        return _fail(f"cannot start: {exc.strerror or exc}{where}", 1)

    if not config.http:
        signal.signal(signal.SIGINT, _interrupt)    # the log's handler (next) finalises the log, then calls this
    uninstall = install_signal_handlers(session.log) if session.log is not None else (lambda: None)
    log_path = session.log.path if session.log is not None else None
    if live is not None:
        note = "" if is_loopback(config.foxglove_host) else " (no authentication: anyone who reaches it can watch)"
        print(f"{PROG}: Foxglove WebSocket {live.url}{note}", file=sys.stderr, flush=True)
    status = 0
    try:
        from ctm_mcp import __version__

        if config.http:
            from ctm_mcp.server.http import auth_for, http_app, serve

            verifier, auth = auth_for(config)
            server = build_server(session.dispatcher, version=__version__, token_verifier=verifier, auth=auth,
                                  log_level=config.log_level)
            host, port = sock.getsockname()[:2]
            shown = f"[{host}]" if ":" in host else host
            print(f"{PROG}: serving http://{shown}:{port}{ENDPOINT}"
                  f"{' (bearer token required)' if verifier else ''}; log {log_path}", file=sys.stderr, flush=True)
            anyio.run(serve, http_app(server, config), sock, config.log_level)
        else:
            server = build_server(session.dispatcher, version=__version__, log_level=config.log_level)
            print(f"{PROG}: serving stdio; log {log_path}", file=sys.stderr, flush=True)
            anyio.run(server.run_stdio_async)
    except KeyboardInterrupt:
        status = 130
    finally:
        uninstall()
        session.close()
    if status == 130 and not config.http:
        # The SDK reads stdin in a worker thread blocked in read(), which no signal interrupts; the interpreter
        # would wait for it forever at exit. Everything is closed and flushed by now.
        _exit_now(status)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
