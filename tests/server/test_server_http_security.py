"""HTTP security of the real server: the bearer token (401 and nothing else without it; from the command line, the
environment or a file), the Host/Origin checks against DNS rebinding (also on a loopback address other than
127.0.0.1), and the refusal to bind a non-loopback address without a token."""

from __future__ import annotations

import subprocess

import httpx2
import pytest

from server_harness import INITIALIZE, SERVER, TOKEN, http_post, http_remote, server_env, start_http_server


@pytest.fixture(scope="module")
def guarded(module_dir):
    """A server on 127.0.0.1 that still requires the token (--require-auth), as a non-loopback bind would."""
    server = start_http_server(module_dir / "guarded", "--require-auth", "--auth-token", TOKEN)
    yield server
    server.stop()


def test_without_a_token_the_answer_is_401_and_nothing_else(guarded):
    for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": TOKEN},
                    {"Authorization": f"Basic {TOKEN}"}):
        r = http_post(guarded.url, INITIALIZE, headers)
        assert r.status_code == 401, (headers, r.status_code, r.text)
        assert set(r.json()) == {"error", "error_description"} and r.json()["error"] == "invalid_token"
        assert r.headers["www-authenticate"].startswith("Bearer ")
        assert "mcp-session-id" not in {k.lower() for k in r.headers}
    for method in ("GET", "DELETE"):
        r = httpx2.request(method, guarded.url, timeout=30)
        assert r.status_code == 401


def test_with_the_token_the_sdk_client_works(guarded):
    with http_remote(guarded.url, token=TOKEN) as remote:
        result = remote.call("query_scene")
        assert not result.is_error and result.structured_content["robot"]["location"] == "user"
    r = http_post(guarded.url, INITIALIZE, {"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200


def test_dns_rebinding_checks_stay_on(guarded):
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = http_post(guarded.url, INITIALIZE, {**auth, "Host": "evil.example"})
    assert r.status_code == 421
    r = http_post(guarded.url, INITIALIZE, {**auth, "Origin": "http://evil.example"})
    assert r.status_code == 403
    port = guarded.url.rsplit(":", 1)[1].split("/")[0]
    r = http_post(guarded.url, INITIALIZE, {**auth, "Host": f"localhost:{port}", "Origin": f"http://localhost:{port}"})
    assert r.status_code == 200


def test_binding_beyond_loopback_needs_a_token(tmp_path):
    for host in ("0.0.0.0", "192.0.2.10", "::"):
        p = subprocess.run([*SERVER, "--http", "--host", host, "--log-dir", str(tmp_path)], capture_output=True,
                           text=True, timeout=60, env=server_env())
        assert p.returncode == 2 and p.stdout == ""
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "needs a bearer token" in lines[0] and "Traceback" not in p.stderr
    assert not list(tmp_path.iterdir()), "nothing is built or logged before the check"


def test_the_token_may_come_from_the_environment(module_dir):
    server = start_http_server(module_dir / "env", "--host", "0.0.0.0", "--allowed-host", "robot.example",
                               env=server_env(CTM_MCP_AUTH_TOKEN=TOKEN))
    try:
        url = server.url.replace("0.0.0.0", "127.0.0.1")
        port = url.rsplit(":", 1)[1].split("/")[0]
        assert http_post(url, INITIALIZE).status_code == 401
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert http_post(url, INITIALIZE, {**auth, "Host": f"robot.example:{port}"}).status_code == 200
        assert http_post(url, INITIALIZE, {**auth, "Host": f"other.example:{port}"}).status_code == 421
        assert "bearer token required" in server.stderr()
    finally:
        server.stop()


def test_another_loopback_address_accepts_its_own_host_and_a_token_file(module_dir):
    """Bound to 127.0.0.2 (loopback, but not one of the loopback names), the server accepts Host: 127.0.0.2:PORT;
    the token comes from a file, so it is not on the command line."""
    token_file = module_dir / "token"
    token_file.write_text(f"  {TOKEN}  \nsecond line ignored\n")
    server = start_http_server(module_dir / "loopback2", "--host", "127.0.0.2", "--require-auth",
                               "--auth-token-file", str(token_file))
    try:
        assert server.url.startswith("http://127.0.0.2:")
        port = server.url.rsplit(":", 1)[1].split("/")[0]
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert http_post(server.url, INITIALIZE).status_code == 401
        r = http_post(server.url, INITIALIZE, {**auth, "Origin": f"http://127.0.0.2:{port}"})
        assert r.status_code == 200, r.text                   # the Host httpx sends is 127.0.0.2:PORT
        assert http_post(server.url, INITIALIZE, {**auth, "Host": f"127.0.0.3:{port}"}).status_code == 421
        assert http_post(server.url, INITIALIZE, {**auth, "Origin": "http://127.0.0.3"}).status_code == 403
        with http_remote(server.url, token=TOKEN) as remote:
            assert not remote.call("query_scene").is_error
        cmdline = open(f"/proc/{server.proc.pid}/cmdline", "rb").read().decode()
        assert TOKEN not in cmdline and str(token_file) in cmdline
    finally:
        server.stop()


@pytest.mark.parametrize("case", ["missing", "empty", "blank", "directory", "binary"])
def test_a_bad_token_file_is_a_one_line_startup_error(tmp_path, case):
    path = tmp_path / "token"
    if case == "empty":
        path.write_text("")
    elif case == "blank":
        path.write_text("   \n" + TOKEN + "\n")                # the token must be on the first line
    elif case == "directory":
        path.mkdir()
    elif case == "binary":
        path.write_bytes(b"\xff\xfe\x00token")
    log_dir = tmp_path / "runs"
    p = subprocess.run([*SERVER, "--http", "--auth-token-file", str(path), "--log-dir", str(log_dir)],
                       capture_output=True, text=True, timeout=60, env=server_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 2 and p.stdout == "", (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith("ctm-mcp-server: error: ") and "auth token file" in lines[0] and str(path) in lines[0]
    assert ("empty" in lines[0]) == (case in ("empty", "blank"))
    assert not log_dir.exists(), "nothing is built or logged before the check"
