"""Zenoh settings (loopback only unless allowed, errors that name the key, what reaches the config)
and sessions (no socket without a listen endpoint, closed on exceptions)."""

from __future__ import annotations

import ipaddress
import os
import time
from typing import Any

import pytest
import zenoh
from pydantic import ValidationError

from bridge.zenoh.session import ZenohSettings, build_config, endpoint_problem, free_loopback_port, open_session
from tests.bridge.zenoh.loopback import non_loopback, process_sockets, socket_inodes


def test_proc_parsing_sees_a_plain_socket() -> None:
    import socket

    with socket.socket() as bound, socket.socket(socket.AF_INET6) as wildcard:
        bound.bind(("127.0.0.1", 0))
        bound.listen()
        wildcard.bind(("::", 0))
        wildcard.listen()
        sockets, families = process_sockets(os.getpid())
        mine = {s.local_port: s for s in sockets}
        port, port6 = bound.getsockname()[1], wildcard.getsockname()[1]
        assert mine[port].local == ipaddress.ip_address("127.0.0.1") and mine[port].state == 0x0A
        assert mine[port6].local == ipaddress.ip_address("::")
        assert non_loopback([mine[port6]]) == [mine[port6]]
        assert non_loopback([mine[port]]) == []
        assert families["packet"] == 0


# -- settings -----------------------------------------------------------------------------------------


def _error(**kwargs: Any) -> tuple[tuple[str | int, ...], str]:
    with pytest.raises(ValidationError) as info:
        ZenohSettings(**kwargs)
    error = info.value.errors()[0]
    return error["loc"], error["msg"]


def test_defaults_are_loopback_and_listen_on_nothing() -> None:
    settings = ZenohSettings()
    assert (settings.mode, settings.listen, settings.connect) == ("peer", [], [])
    assert settings.shared_memory and not settings.allow_non_loopback
    config = build_config(settings)
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("scouting/gossip/enabled") == "false"
    assert config.get_json("listen/endpoints") == "[]"
    assert config.get_json("connect/endpoints") == "[]"
    assert config.get_json("transport/shared_memory/enabled") == "true"
    # the trap build_config avoids: unset, Zenoh's own defaults listen on every interface
    assert "tcp/[::]:0" in zenoh.Config().get_json("listen/endpoints")


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tcp/localhost:7447",
        "tcp/[::1]:7447",
        "tls/127.0.0.1:7448",
        "tcp/127.0.0.1:0",
        "unix-socket//tmp/lvd.sock",
    ],
)
def test_loopback_endpoints_are_accepted(endpoint: str) -> None:
    assert endpoint_problem(endpoint, listening=True) is None
    settings = ZenohSettings(listen=[endpoint])
    assert build_config(settings).get_json("listen/endpoints") == f'["{endpoint}"]'


SECURE: dict[str, Any] = {
    "tls": {
        "root_ca_certificate": "/etc/lvd/ca.pem",
        "enable_mtls": True,
        "listen_certificate": "/etc/lvd/node.pem",
        "listen_private_key": "/etc/lvd/node.key",
    },
    "access_control": {"enabled": True, "default_permission": "deny"},
}


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/0.0.0.0:7447",
        "tcp/[::]:7447",
        "tcp/192.168.1.10:7447",
        "tcp/10.0.0.1:7447",
        "tcp/127.0.0.2:7447",
        "tcp/example.com:7447",
        "udp/127.0.0.1:7447",
        "quic/127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:99999",
        "tcp/127.0.0.1:7447#iface=eth0",
        "tcp/127.0.0.1:7447?prio=1",
        "127.0.0.1:7447",
        "",
    ],
)
def test_other_endpoints_are_rejected_unless_allowed(endpoint: str) -> None:
    for key in ("listen", "connect"):
        loc, msg = _error(**{key: ["tcp/127.0.0.1:7447", endpoint]})
        assert loc == (key,)
        assert f"{key}[1] = {endpoint!r}" in msg
    if endpoint_problem(endpoint, allow_non_loopback=True) is None:
        # allowed only in a secured deployment (tests/security/test_zenoh_mtls_acl.py), and over TLS
        assert "allow_non_loopback needs mutual TLS" in str(_error(listen=[endpoint], allow_non_loopback=True)[1])
        if not endpoint.startswith("quic/"):  # QUIC is TLS already
            loc, msg = _error(listen=[endpoint], allow_non_loopback=True, **SECURE)
            assert loc == () and "it would be plaintext" in msg
        over_tls = "tls/" + endpoint.partition("/")[2]
        assert ZenohSettings(listen=[over_tls], allow_non_loopback=True, **SECURE).listen == [over_tls]


def test_connect_port_zero_is_rejected() -> None:
    loc, msg = _error(connect=["tcp/127.0.0.1:0"])
    assert loc == ("connect",) and "port 0" in msg


def test_settings_errors_name_the_key() -> None:
    assert _error(mode="bridge")[0] == ("mode",)
    assert _error(listne=[])[0] == ("listne",)  # extra="forbid"
    loc, msg = _error(mode="client")
    assert loc == ("connect",) and "client" in msg
    loc, msg = _error(tls={"bogus": 1})
    assert loc == ("tls",) and "transport/link/tls" in msg and "bogus" in msg
    loc, msg = _error(access_control={"enabled": "maybe"})
    assert loc == ("access_control",)
    loc, msg = _error(extra={"transport/unicast/no_such_key": 1})
    assert loc == ("extra",) and "transport/unicast/no_such_key" in msg
    for reserved in ("listen/endpoints", "connect/endpoints", "scouting/multicast/enabled", "mode"):
        loc, msg = _error(extra={reserved: True}, allow_non_loopback=True)
        assert loc == ("extra",) and reserved in msg


def test_passthrough_and_extra_reach_the_config() -> None:
    settings = ZenohSettings(
        mode="client",
        connect=["tcp/127.0.0.1:7447"],
        shared_memory=False,
        tls={"root_ca_certificate": "/etc/lvd/ca.pem"},
        access_control={"enabled": True, "default_permission": "deny"},
        extra={"transport/unicast/max_links": 2, "timestamping/enabled": True},
    )
    config = build_config(settings)
    assert config.get_json("mode") == '"client"'
    assert "/etc/lvd/ca.pem" in config.get_json("transport/link/tls/root_ca_certificate")
    assert config.get_json("access_control/enabled") == "true"
    assert config.get_json("transport/unicast/max_links") == "2"
    assert config.get_json("transport/shared_memory/enabled") == "false"
    assert config.get_json("scouting/multicast/enabled") == "false"


@pytest.mark.parametrize("mode", ["peer", "router"])
def test_empty_listen_opens_no_socket(mode: str) -> None:
    before = socket_inodes(os.getpid())
    with open_session(ZenohSettings(mode=mode)) as session:  # type: ignore[arg-type]
        time.sleep(0.2)  # kept: a window for a socket to show up, which must not happen
        sockets, _ = process_sockets(os.getpid())
        assert [s for s in sockets if s.inode not in before] == []  # no TCP/UDP socket at all
        assert not session.is_closed()
    assert session.is_closed()


def test_open_session_closes_on_exceptions() -> None:
    with pytest.raises(KeyError), open_session(ZenohSettings()) as session:
        raise KeyError("boom")
    assert session.is_closed()


def test_free_loopback_port() -> None:
    assert 1024 <= free_loopback_port() <= 65535
