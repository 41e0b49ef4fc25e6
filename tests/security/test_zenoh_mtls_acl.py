"""Zenoh mutual TLS and access control, on loopback with certificates the test makes
(tests/security/certs.py): the real daemon runs on the shipped example configuration
(deploy/config.mtls-acl.example.toml, only its paths and port moved into the test's folder), and a
node whose certificate has another CN (same CA) can neither put on the engage key nor publish
camera frames nor read the status, while the operator's signed command and the camera's frames
arrive. And the settings: `allow_non_loopback` without mutual TLS and deny-by-default access
control is an error naming what is missing; `extra` refuses the admin space and plugins."""

from __future__ import annotations

import argparse
import asyncio
import copy
import time
import tomllib
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pydantic import ValidationError

from bridge.cli.engage import add_engage_commands, run_engage_command
from bridge.daemon.config import load_settings
from bridge.daemon.daemon import Daemon
from bridge.daemon.policy_setup import build_daemon
from bridge.wire.codec import encode
from bridge.zenoh.session import ZenohSettings, build_config, free_loopback_port, open_session
from tests import samples
from tests.operator_keys import OperatorKey
from tests.security.certs import CertAuthority, NodeCert
from vehicle.params import preset

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime]

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "config.mtls-acl.example.toml"
VEHICLE = "car1"  # the example's
QUIET_S = 1.5  # s a denied message is given to arrive (it must not): status goes out at 1 Hz


def example_zenoh() -> dict[str, Any]:
    table: dict[str, Any] = tomllib.loads(EXAMPLE.read_text())["zenoh"]
    return table


def zenoh_error(table: dict[str, Any]) -> str:
    with pytest.raises(ValidationError) as error:
        ZenohSettings(**table)
    return str(error.value)


def test_the_example_is_a_valid_secure_deployment() -> None:
    settings = ZenohSettings(**example_zenoh())
    assert settings.allow_non_loopback and settings.listen == ["tls/0.0.0.0:7447"]
    config = build_config(settings)
    assert config.get_json("transport/link/tls/enable_mtls") == "true"
    assert config.get_json("access_control/default_permission") == '"deny"'


def test_allow_non_loopback_requires_mutual_tls_and_deny_by_default() -> None:
    base = example_zenoh()
    cases: list[tuple[str, Any, str]] = [
        ("tls", None, "tls.enable_mtls must be true"),
        ("tls", {**base["tls"], "enable_mtls": False}, "tls.enable_mtls must be true"),
        ("tls", {k: v for k, v in base["tls"].items() if k != "root_ca_certificate"}, "tls.root_ca_certificate"),
        ("tls", {k: v for k, v in base["tls"].items() if not k.startswith("listen_")}, "tls.listen_certificate and"),
        ("tls", {k: v for k, v in base["tls"].items() if k != "listen_private_key"}, "tls.listen_private_key missing"),
        ("access_control", None, 'access_control must be enabled with default_permission "deny"'),
        ("access_control", {**base["access_control"], "default_permission": "allow"}, "default_permission"),
        ("access_control", {**base["access_control"], "enabled": False}, "access_control must be enabled"),
        ("listen", ["tcp/0.0.0.0:7447"], "not tls/ (or quic/): it would be plaintext"),
        ("connect", ["tcp/192.168.1.20:7447"], "'tcp/192.168.1.20:7447' is not loopback and not tls/"),
    ]
    for key, value, expected in cases:
        table = copy.deepcopy(base)
        if value is None:
            del table[key]
        else:
            table[key] = value
        message = zenoh_error(table)
        assert "allow_non_loopback needs mutual TLS and deny-by-default access control" in message
        assert expected in message, (key, message)
    # a client that only connects needs mutual TLS, not an access control of its own
    client = {"mode": "client", "allow_non_loopback": True, "connect": ["tls/192.168.1.10:7447"], "tls": base["tls"]}
    assert ZenohSettings(**client).mode == "client"
    assert "tls.enable_mtls" in zenoh_error({**client, "tls": None})
    # the daemon's configuration names the section
    with pytest.raises(Exception, match="zenoh: Value error, allow_non_loopback needs"):
        load_settings(cli={"zenoh": {"allow_non_loopback": True, "listen": ["tls/0.0.0.0:7447"]}})


@pytest.mark.parametrize(
    "key",
    [
        "adminspace/permissions/write",
        "adminspace/enabled",
        "/adminspace/permissions/read",
        "plugins_loading/enabled",
        "plugins_loading/search_dirs",
        "plugins/rest/http_port",
        "plugins/storage_manager/storages",
    ],
)
def test_extra_refuses_the_admin_space_and_plugins(key: str) -> None:
    message = zenoh_error({"extra": {key: True}})
    assert "is not configurable here" in message and key.strip("/").split("/")[0] in message


# -- the real daemon behind mutual TLS and the example's access control ----------------------------


def client_tls(ca: CertAuthority, node: NodeCert) -> dict[str, Any]:
    return {
        "root_ca_certificate": str(ca.certificate),
        "enable_mtls": True,
        "connect_private_key": str(node.private_key),
        "connect_certificate": str(node.certificate),
        "verify_name_on_connect": True,  # the daemon's certificate says localhost
    }


@contextmanager
def clients(endpoint: str, ca: CertAuthority, nodes: dict[str, NodeCert]) -> Iterator[dict[str, zenoh.Session]]:
    with ExitStack() as stack:
        yield {
            name: stack.enter_context(
                open_session(ZenohSettings(mode="client", connect=[endpoint], tls=client_tls(ca, node)))
            )
            for name, node in nodes.items()
        }


async def wait_for(predicate: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


def received(daemon: Daemon, name: str) -> int:
    sub = getattr(daemon.status_report, f"{name}_sub")
    return int(sub.received + sum(sub.rejected.values()))


async def test_only_the_named_certificates_reach_the_real_daemon(
    tmp_path: Path, operator_key: OperatorKey, capsys: pytest.CaptureFixture[str]
) -> None:
    etc = tmp_path / "etc"
    ca = CertAuthority(etc / "tls")
    certs = {name: ca.issue(name) for name in ("daemon", "operator", "camera", "intruder")}
    (etc / "operators").mkdir()
    (etc / "operators" / "alice.pub").write_bytes(operator_key.public_path.read_bytes())
    port = free_loopback_port()
    endpoint = f"tls/localhost:{port}"
    config = tmp_path / "config.toml"
    text = EXAMPLE.read_text()
    assert "/etc/lvd-nmpc/" in text and "tls/0.0.0.0:7447" in text
    config.write_text(text.replace("/etc/lvd-nmpc/", f"{etc}/").replace("tls/0.0.0.0:7447", endpoint))
    settings = load_settings(
        config,
        cli={
            "policy": "dwa-nmpc",  # no weights to load: the links are the point
            "models.perception_process": False,
            "can.interface": "virtual",
            "can.channel": f"lvd-mtls-{port}",
            "log.enabled": False,
            "log.directory": str(tmp_path / "logs"),  # the operator commands' counter file
        },
    )
    assert settings.zenoh.allow_non_loopback and settings.zenoh.access_control is not None
    operator_config = tmp_path / "operator.toml"
    operator_config.write_text(
        '[zenoh]\nmode = "client"\n[zenoh.tls]\n'
        + "".join(f"{k} = {v!r}\n".replace("True", "true") for k, v in client_tls(ca, certs["operator"]).items())
    )
    daemon = build_daemon(settings, preset(settings.vehicle_preset))
    seen: dict[str, list[bytes]] = {"intruder": [], "operator": []}  # statuses received
    async with daemon:
        with clients(endpoint, ca, {n: certs[n] for n in ("camera", "intruder", "operator")}) as nodes:
            watchers = [
                nodes[name].declare_subscriber(f"lvd/{VEHICLE}/status", lambda s, n=name: seen[n].append(b""))
                for name in seen
            ]
            # the intruder (a certificate of the same CA, CN=intruder) even holds a validly signed command
            nodes["intruder"].put(f"lvd/{VEHICLE}/engage", operator_key.payload(VEHICLE, key_id="alice"))
            nodes["intruder"].put(f"lvd/{VEHICLE}/camera/front", encode(samples.camera(0)))
            await asyncio.sleep(QUIET_S)
            assert received(daemon, "camera") == 0
            assert not daemon.supervisor.commands  # nothing reached the command gate
            # the camera node's frames arrive
            nodes["camera"].put(f"lvd/{VEHICLE}/camera/front", encode(samples.camera(1)))
            await wait_for(lambda: received(daemon, "camera") == 1, 5, "the camera node's frame")
            # the operator's signed engage arrives and is answered on the status the operator may read
            # (refused: no ECU answers on this bus, which is the daemon's own reason)
            args = argparse.ArgumentParser(prog="lvd")
            add_engage_commands(args.add_subparsers(dest="command", required=True))
            argv = ["engage", "--config", str(operator_config), "--zenoh-connect", endpoint, "--vehicle", VEHICLE]
            parsed = args.parse_args([*argv, "--key", str(operator_key.private_path), "--key-id", "alice"])
            assert await asyncio.to_thread(run_engage_command, parsed) == 1
            err = capsys.readouterr().err
            assert "engage refused by the daemon:" in err and "not received" in err, err
            assert [(c.key_id, c.outcome) for c in daemon.supervisor.commands] == [("alice", "refused")]
            assert not any(k.startswith("engage.refused.") for k in daemon.status().counters)  # authentic
            nodes["intruder"].put(f"lvd/{VEHICLE}/camera/front", encode(samples.camera(2)))
            await asyncio.sleep(QUIET_S)
            assert received(daemon, "camera") == 1
            for watcher in watchers:
                watcher.undeclare()
    # the status goes only to the certificates allowed to watch
    assert len(seen["operator"]) >= 3 and seen["intruder"] == []
