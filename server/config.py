"""The server's configuration: one typed object, loadable from a TOML or JSON file, overridden by the command line.

Precedence, lowest first: the defaults below, the ``--config`` file, the environment (``CTM_MCP_AUTH_TOKEN`` for
the token, ``CTM_MCP_ALLOWED_HOSTS`` for a comma-separated list of allowed Host names), the command-line flags.
The token may also be read from a file (``auth-token-file``, ``--auth-token-file``: its first line, stripped),
which keeps it out of the process list; a token and a token file from the same source are an error, and one from
a higher source replaces the other from a lower one.
File keys are the flags' names without the dashes, with ``-`` or ``_``
(``log-dir`` or ``log_dir``)::

    # ctm-mcp.toml
    http = true
    host = "0.0.0.0"
    port = 8765
    allowed-hosts = ["robot.local", "192.168.1.20"]
    scene = "coke on table, sponge on far counter"
    seed = 3
    base = "floating"
    log-dir = "runs"
    gate = "on"
"""

from __future__ import annotations

import ipaddress
import json
import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator

from ctm_mcp.server.gate import GateMode

AUTH_TOKEN_ENV = "CTM_MCP_AUTH_TOKEN"
ALLOWED_HOSTS_ENV = "CTM_MCP_ALLOWED_HOSTS"
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
ENDPOINT = "/mcp"


class ConfigError(ValueError):
    """A configuration that cannot run; the message is one line for the user."""


class ServerConfig(BaseModel):
    """Everything ``ctm-mcp-server`` can be told."""

    model_config = ConfigDict(extra="forbid")

    sim: bool = Field(default=True, description="Serve the simulated kitchen (the only robot backend).")
    http: bool = Field(default=False, description="Serve streamable HTTP instead of stdio.")
    host: str = Field(default=DEFAULT_HOST, description="HTTP bind address.")
    port: int = Field(default=DEFAULT_PORT, ge=0, le=65535, description="HTTP port (0: any free port).")
    allowed_hosts: list[str] = Field(default_factory=list,
                                     description="Extra Host header values accepted (DNS-rebinding protection).")
    auth_token: SecretStr | None = Field(default=None, description="Bearer token clients must send over HTTP.")
    auth_token_file: Path | None = Field(default=None, description="A file whose first line is the bearer token.")
    require_auth: bool = Field(default=False, description="Require the token even on a loopback address.")
    base: Literal["planar", "floating"] = Field(
        default="planar", description="The robot's body: the planar base (x, y, yaw actuated at standing height) or "
        "the free-floating G1 that stands on the whole-body QP and walks on the pretrained policy.")
    scene: str | None = Field(default=None, description="Scene spec; None: the default kitchen.")
    seed: int = Field(default=0, ge=0, le=2**32 - 1)
    log_dir: Path = Field(default=Path("runs"), description="Where the session's MCAP file is written.")
    gate: GateMode = Field(default="on", description="The thinking layer's gate on motions: on, shadow or off.")
    gate_weights: Path | None = Field(default=None, description="CTM weights file; None: the ones in the package.")
    gamma: float | None = Field(default=None, ge=0.0, le=1.0,
                                description="Certainty an execute needs; None: the weights' config (0.45).")
    gate_deadline_ms: float | None = Field(default=None, gt=0.0,
                                           description="Wall-clock deadline of one decision; None: 300 ms.")
    joint_state_hz: float = Field(default=100.0, ge=50.0, le=500.0,
                                  description="Rate of /robot/joint_states in sim time while anything moves.")
    log_max_mb: float = Field(default=256.0, ge=0.0,
                              description="Size cap of one session log file (MiB): past it the file is finalised "
                                          "and the next part, ...-partN.mcap, started; 0: no cap.")
    log_total_mb: float = Field(default=4096.0, ge=0.0,
                                description="Cap on all parts of the session log together (MiB): past it telemetry "
                                            "stops (calls, gate decisions, end-of-job samples go on); 0: no cap.")
    log_idle_hz: float = Field(default=5.0, ge=0.0, le=500.0,
                               description="Rate of joint states and object poses in sim time while the robot is "
                                           "still; 0: the full rate.")
    log_writer: Literal["process", "thread"] = Field(
        default="process", description="Where the session log is encoded and written: a writer process beside the "
        "server (off the control loop's GIL) or a thread of the server's own process.")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = "WARNING"
    foxglove_port: int | None = Field(default=None, ge=0, le=65535,
                                      description="Stream the session log's topics live to Foxglove over WebSocket "
                                                  "on this port (0: any free port); None: off.")
    foxglove_host: str = Field(default=DEFAULT_HOST, description="Bind address of the Foxglove WebSocket server.")

    @field_validator("host", "foxglove_host")
    @classmethod
    def _host(cls, v: str) -> str:
        v = v.strip()
        if not v:
            raise ValueError("must not be empty")
        return v

    @field_validator("log_level", mode="before")
    @classmethod
    def _level(cls, v: Any) -> Any:
        return v.upper() if isinstance(v, str) else v

    @property
    def loopback(self) -> bool:
        """Whether ``host`` only accepts connections from this machine."""
        return is_loopback(self.host)

    @property
    def token(self) -> str | None:
        return self.auth_token.get_secret_value() if self.auth_token is not None else None

    def check(self) -> None:
        """Raise :class:`ConfigError` for a configuration that must not run."""
        if self.http and self.token is None and (not self.loopback or self.require_auth):
            why = "--require-auth is set" if self.loopback else f"binding {self.host} (not loopback)"
            raise ConfigError(f"{why} needs a bearer token: pass --auth-token-file PATH or --auth-token TOKEN, or "
                              f"set {AUTH_TOKEN_ENV}")
        if self.token is not None and len(self.token) < 16:
            raise ConfigError("the auth token is too short: use at least 16 characters (e.g. openssl rand -hex 24)")

    def transport_hosts(self) -> tuple[list[str], list[str]]:
        """The Host and Origin header values the DNS-rebinding check accepts: the loopback names, ``allowed_hosts``
        and the bind address itself when it is a concrete address (any loopback one too, e.g. 127.0.0.2: a client
        reaching the server there sends it as Host). A name without a port is accepted with any port."""
        names = ["127.0.0.1", "localhost", "[::1]", *self.allowed_hosts]
        if self.host.strip("[]") not in ("0.0.0.0", "::"):
            names.append(self.host)
        hosts: list[str] = []
        origins: list[str] = []
        for name in dict.fromkeys(_bracket_ipv6(n.strip()) for n in names if n.strip()):
            has_port = "]:" in name if name.startswith("[") else ":" in name
            if has_port:
                hosts.append(name)
                origins += [f"http://{name}", f"https://{name}"]
            else:
                hosts += [name, f"{name}:*"]
                origins += [f"http://{name}", f"https://{name}", f"http://{name}:*", f"https://{name}:*"]
        return hosts, origins


def _bracket_ipv6(name: str) -> str:
    try:
        if ipaddress.ip_address(name).version == 6:
            return f"[{name}]"
    except ValueError:
        pass
    return name


def is_loopback(host: str) -> bool:
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _normalise_keys(data: dict[str, Any], source: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = str(k).replace("-", "_")
        if key == "allowed_host":
            key = "allowed_hosts"
        if key in out:
            raise ConfigError(f"{source}: the key {k!r} is given twice")
        out[key] = v
    return out


def read_config_file(path: Path) -> dict[str, Any]:
    """The settings in a TOML (``.toml``) or JSON (anything else) file, keys normalised."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read the config file {path}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8")) if path.suffix.lower() == ".toml" else json.loads(raw)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a table / object of settings")
    return _normalise_keys(data, str(path))


def read_token_file(path: Path) -> str:
    """The bearer token in ``path``: its first line, stripped; :class:`ConfigError` when it is missing, unreadable
    or empty."""
    try:
        with Path(path).open("r", encoding="utf-8") as f:
            line = f.readline(64 * 1024)
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ConfigError(f"cannot read the auth token file {path}: {why}") from None
    token = line.strip()
    if not token:
        raise ConfigError(f"the auth token file {path} is empty: put the token on its first line")
    return token


def load_config(file: Path | None, overrides: dict[str, Any], env: dict[str, str] | None = None) -> ServerConfig:
    """Defaults < ``file`` < environment < ``overrides`` (the flags that were given). A token file is read here."""
    env = os.environ if env is None else env
    merged: dict[str, Any] = {}
    levels: list[tuple[str, dict[str, Any]]] = []
    if file is not None:
        levels.append((str(file), read_config_file(file)))
    from_env: dict[str, Any] = {}
    if env.get(AUTH_TOKEN_ENV):
        from_env["auth_token"] = env[AUTH_TOKEN_ENV]
    if env.get(ALLOWED_HOSTS_ENV):
        from_env["allowed_hosts"] = [h for h in env[ALLOWED_HOSTS_ENV].replace(",", " ").split() if h]
    flags = {k: v for k, v in overrides.items() if v is not None}
    levels += [("the environment", from_env), ("the command line", flags)]
    for source, level in levels:
        given = [k for k in ("auth_token", "auth_token_file") if level.get(k) is not None]
        if len(given) == 2:
            raise ConfigError(f"{source}: give auth-token or auth-token-file, not both")
        if given:  # a token from a higher source replaces a token file from a lower one, and the other way round
            merged.pop("auth_token", None)
            merged.pop("auth_token_file", None)
        merged.update(level)
    try:
        config = ServerConfig.model_validate(merged)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "config"
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        extra = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise ConfigError(f"invalid setting {where.replace('_', '-')}: {msg}{extra}") from None
    if config.auth_token_file is not None:
        config = config.model_copy(update={"auth_token": SecretStr(read_token_file(config.auth_token_file))})
    return config


__all__ = ["ALLOWED_HOSTS_ENV", "AUTH_TOKEN_ENV", "ConfigError", "DEFAULT_HOST", "DEFAULT_PORT", "ENDPOINT",
           "ServerConfig",
           "is_loopback", "load_config", "read_config_file", "read_token_file"]
