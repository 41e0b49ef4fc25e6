"""Zenoh session settings and opening, loopback-only unless a deployment opts out.

Zenoh's defaults are unsafe for a vehicle: a peer listens on every interface (IPv6 any address,
port 0) and a router on every interface at port 7447, with multicast scouting on. `build_config` therefore always
switches multicast and gossip scouting off and always sets `listen/endpoints` and
`connect/endpoints` explicitly — an empty list listens on (connects to) nothing; leaving the key
unset would listen on [::]. Endpoints must be loopback (`tcp/127.0.0.1:<port>`,
`tcp/localhost:<port>`, `tcp/[::1]:<port>`, the same with `tls/`, or `unix-socket/<path>`)
unless `allow_non_loopback` is set.

A deployment that opts out must secure what it opens (`secure_deployment_problems`): mutual TLS
(`tls` with `enable_mtls: true` and a CA), `tls/` (or `quic/`) on every endpoint that is not
loopback, and where others connect to this node (a listener, a router) access control that
denies by default (docs/security.md; deploy/config.mtls-acl.example.toml). `extra` never reaches
the admin space or the plugins: they would let a peer read or rewrite this node's configuration,
or load code into it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import socket
import threading
from collections.abc import Iterator
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

log = logging.getLogger(__name__)

LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "[::1]"})
_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<address>[^?#]+)(?P<rest>[?#].*)?", re.DOTALL)
_HOST_PORT = re.compile(r"(?P<host>\[[^\]]*\]|[^:\[\]]+):(?P<port>[0-9]{1,5})")
MAX_MESSAGE_SIZE = 32 << 20  # bytes, the largest message Zenoh accepts (the camera's cap is 16 MiB)
# Keys that have their own field (or are forced) and may not be set through `extra`.
_RESERVED_KEYS = (
    "mode",
    "listen",
    "connect",
    "scouting",
    "transport/shared_memory",
    "transport/link/tls",
    "access_control",
)
# Keys `extra` refuses outright: the admin space (its permissions let peers read and write this
# node's configuration) and plugins (code loaded into the process, REST/storage endpoints).
_FORBIDDEN_KEYS = ("adminspace", "plugins", "plugins_loading", "plugins_search_dirs")
SECURE_PROTOCOLS = frozenset({"tls", "quic"})  # TLS on the link


class ZenohSettings(BaseModel):
    """How the process joins Zenoh. Errors name the key."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = Field(default="peer", description="Zenoh mode: peer, client or router")
    allow_non_loopback: bool = Field(
        default=False, description="allow endpoints other than loopback; deployments must opt in explicitly"
    )
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on; empty = none")
    connect: list[str] = Field(default_factory=list, validate_default=True, description="endpoints to connect to")
    shared_memory: bool = Field(default=True, description="Zenoh's shared-memory transport between local processes")
    tls: dict[str, Any] | None = Field(default=None, description="passed through as `transport/link/tls`")
    access_control: dict[str, Any] | None = Field(default=None, description="passed through as `access_control`")
    extra: dict[str, Any] = Field(default_factory=dict, description="raw Zenoh config key -> JSON value")

    @field_validator("listen", "connect")
    @classmethod
    def _check_endpoints(cls, endpoints: list[str], info: ValidationInfo) -> list[str]:
        key = info.field_name
        allow = bool(info.data.get("allow_non_loopback", False))
        for i, endpoint in enumerate(endpoints):
            problem = endpoint_problem(endpoint, allow_non_loopback=allow, listening=key == "listen")
            if problem:
                raise ValueError(f"{key}[{i}] = {endpoint!r}: {problem}")
        if key == "connect" and info.data.get("mode") == "client" and not endpoints:
            raise ValueError("a client needs at least one endpoint to connect to (scouting is off)")
        return endpoints

    @field_validator("tls", "access_control")
    @classmethod
    def _check_passthrough(cls, value: dict[str, Any] | None, info: ValidationInfo) -> dict[str, Any] | None:
        if value is not None:
            zenoh_key = "transport/link/tls" if info.field_name == "tls" else "access_control"
            _try_insert(zenoh_key, value, f"{info.field_name} (Zenoh `{zenoh_key}`)")
        return value

    @field_validator("extra")
    @classmethod
    def _check_extra(cls, extra: dict[str, Any]) -> dict[str, Any]:
        for key, value in extra.items():
            head = key.strip("/").split("/")[0]
            if head in _FORBIDDEN_KEYS:
                raise ValueError(
                    f"extra[{key!r}]: `{head}` is not configurable here: the admin space and plugins would let "
                    "a peer read or rewrite this node's configuration or load code into it"
                )
            reserved = next((r for r in _RESERVED_KEYS if key == r or key.startswith(r + "/")), None)
            if reserved is not None:
                raise ValueError(f"extra[{key!r}]: `{reserved}` is set by its own field (or forced), not by `extra`")
            _try_insert(key, value, f"extra[{key!r}]")
        return extra

    @model_validator(mode="after")
    def _check_deployment(self) -> ZenohSettings:
        if self.allow_non_loopback:
            problems = secure_deployment_problems(self)
            if problems:
                raise ValueError(
                    "allow_non_loopback needs mutual TLS and deny-by-default access control: " + "; ".join(problems)
                )
        return self


def secure_deployment_problems(settings: ZenohSettings) -> list[str]:
    """What a session that may use non-loopback endpoints lacks (empty: nothing)."""
    problems = []
    tls = settings.tls or {}
    if tls.get("enable_mtls") is not True:
        problems.append("tls.enable_mtls must be true (both sides prove who they are with a certificate)")
    if not _has_pem(tls, "root_ca_certificate"):
        problems.append("tls.root_ca_certificate is missing (the CA the peers' certificates must chain to)")
    endpoints = [("listen", e) for e in settings.listen] + [("connect", e) for e in settings.connect]
    for key, endpoint in endpoints:
        if endpoint_problem(endpoint, listening=key == "listen") is None:
            continue  # loopback: nothing leaves the machine
        if endpoint.split("/", 1)[0] not in SECURE_PROTOCOLS:
            problems.append(f"{key} {endpoint!r} is not loopback and not tls/ (or quic/): it would be plaintext")
        else:
            names = (f"{key}_certificate", f"{key}_private_key")
            missing = [f"tls.{name}" for name in names if not _has_pem(tls, name)]
            if missing:
                problems.append(f"{key} {endpoint!r}: {' and '.join(missing)} missing (this node's certificate)")
    accepts = settings.mode == "router" or any(endpoint_problem(e) is not None for e in settings.listen)
    acl = settings.access_control or {}
    if accepts and (acl.get("enabled") is not True or acl.get("default_permission") != "deny"):
        problems.append(
            'access_control must be enabled with default_permission "deny" where others connect '
            "(a non-loopback listener or a router): only the named certificates may put or subscribe"
        )
    return problems


def _has_pem(tls: dict[str, Any], name: str) -> bool:
    """`name` is given as a file or inline (Zenoh's `<name>_base64`)."""
    return bool(tls.get(name) or tls.get(f"{name}_base64"))


def endpoint_problem(endpoint: str, *, allow_non_loopback: bool = False, listening: bool = True) -> str | None:
    """Why `endpoint` is not acceptable, or None when it is."""
    match = _ENDPOINT.fullmatch(endpoint)
    if match is None:
        return "not a Zenoh endpoint `<protocol>/<address>`"
    if allow_non_loopback:
        return None
    proto, address, rest = match["proto"], match["address"], match["rest"]
    if rest:
        return "metadata or configuration (`?`/`#`) is only allowed with allow_non_loopback"
    if proto == "unix-socket":
        return None
    if proto not in ("tcp", "tls"):
        return f"protocol {proto!r} is not loopback-only; use tcp/, tls/ or unix-socket/ (or allow_non_loopback)"
    host_port = _HOST_PORT.fullmatch(address)
    if host_port is None:
        return "address must be <host>:<port>"
    if host_port["host"] not in LOOPBACK_HOSTS:
        return f"host {host_port['host']} is not loopback (127.0.0.1, localhost, [::1]); set allow_non_loopback"
    port = int(host_port["port"])
    if not (0 if listening else 1) <= port <= 65535:
        return f"port {port} out of range"
    return None


def _try_insert(key: str, value: Any, where: str) -> None:
    try:
        zenoh.Config().insert_json5(key, json.dumps(value))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: not JSON: {exc}") from None
    except zenoh.ZError as exc:
        raise ValueError(f"{where}: Zenoh rejects it: {exc}") from None


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """The Zenoh config of `settings`: scouting off, listen/connect always explicit."""
    config = zenoh.Config()
    for key, value in settings.extra.items():
        config.insert_json5(key, json.dumps(value))
    if settings.tls is not None:
        config.insert_json5("transport/link/tls", json.dumps(settings.tls))
    if settings.access_control is not None:
        config.insert_json5("access_control", json.dumps(settings.access_control))
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    # Always explicit, also when empty: unset, Zenoh's per-mode default listens on every interface.
    config.insert_json5("listen/endpoints", json.dumps(settings.listen))
    config.insert_json5("connect/endpoints", json.dumps(settings.connect))
    config.insert_json5("transport/shared_memory/enabled", json.dumps(settings.shared_memory))
    # Zenoh's own cap on one message (its default 1 GiB): above the daemon's per-key caps, so a
    # peer cannot make the transport buffer a huge payload before a subscriber sees it
    if "transport/link/rx/max_message_size" not in settings.extra:
        config.insert_json5("transport/link/rx/max_message_size", json.dumps(MAX_MESSAGE_SIZE))
    return config


_open_sessions: dict[int, zenoh.Session] = {}  # id -> session, those open_session has not closed yet
_exit_hook_installed = False


def _close_leftover_sessions() -> None:
    """At interpreter exit: close the sessions a crashed or abandoned task left open. A session with
    a callback subscriber left open hangs the exit (ENVIRONMENT.md) before `atexit` handlers run, so
    this runs from `threading`'s own exit hook, the one concurrent.futures uses."""
    for session in list(_open_sessions.values()):
        log.warning("closing a Zenoh session left open at exit")
        with contextlib.suppress(Exception):
            session.close()  # type: ignore[no-untyped-call]
    _open_sessions.clear()


def _track(session: zenoh.Session) -> None:
    global _exit_hook_installed
    if not _exit_hook_installed:
        threading._register_atexit(_close_leftover_sessions)  # type: ignore[attr-defined]
        _exit_hook_installed = True
    _open_sessions[id(session)] = session


@contextlib.contextmanager
def open_session(settings: ZenohSettings) -> Iterator[zenoh.Session]:
    """A Zenoh session of `settings`, closed on exit (also on exceptions, and at interpreter exit if
    the body never ended): an unclosed session hangs the interpreter at exit."""
    session = zenoh.open(build_config(settings))
    _track(session)
    try:
        yield session
    finally:
        _open_sessions.pop(id(session), None)
        try:
            session.close()  # type: ignore[no-untyped-call]  # zenoh stub lacks "-> None"
        except zenoh.ZError as exc:  # closing must not mask the body's exception
            log.warning("closing the Zenoh session failed: %s", exc)


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port
