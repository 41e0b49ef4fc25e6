"""`lvd keygen`, the argument checks of `lvd engage`, and how it follows an answer that is pending
(the ECUs re-armed first) or missing, against a Zenoh peer speaking the daemon's side of the
protocol (the real daemon's answers: tests/security/test_signed_engage.py)."""

from __future__ import annotations

import argparse
import stat
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from bridge.cli.engage import add_engage_commands, run_engage_command
from bridge.daemon.config import load_settings
from bridge.wire.messages import CommandResult, Status
from bridge.wire.signed import decode_command, load_private_key, public_key_base64
from tests.bridge.cli.test_status import status_daemon


def run(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="lvd")
    add_engage_commands(parser.add_subparsers(dest="command", required=True))
    return run_engage_command(parser.parse_args(list(argv)))


def test_keygen_writes_a_pair_the_daemon_configuration_takes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run("keygen", "--key-id", "alice", "--dir", str(tmp_path)) == 0
    key = load_private_key(tmp_path / "alice.key")
    assert stat.S_IMODE((tmp_path / "alice.key").stat().st_mode) == 0o600
    out = capsys.readouterr().out
    assert public_key_base64(key.public_key()) in out and str((tmp_path / "alice.pub").resolve()) in out
    for spec in (str(tmp_path / "alice.pub"), public_key_base64(key.public_key())):
        settings = load_settings(overrides=(f'engage.operator_keys={{"alice": "{spec}"}}',))
        assert settings.engage.public_keys()["alice"] == key.public_key()
    before = (tmp_path / "alice.key").read_bytes()
    assert run("keygen", "--key-id", "alice", "--dir", str(tmp_path)) == 2  # never over a key
    assert (tmp_path / "alice.key").read_bytes() == before
    assert run("keygen", "--key-id", "a/b", "--dir", str(tmp_path)) == 2
    assert "exists" in capsys.readouterr().err


def test_engage_refuses_bad_arguments_before_sending(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run("keygen", "--key-id", "op", "--dir", str(tmp_path)) == 0
    key = str(tmp_path / "op.key")
    cases = [
        ((), "--key PATH is required"),
        (("--key", str(tmp_path / "op.pub")), "not an unencrypted PEM private key"),
        (("--key", str(tmp_path / "missing.key")), "No such file"),
        (("--key", key, "--validity", "0"), "must be positive"),
        (("--key", key, "--vehicle", "a/b"), "vehicle name"),
        (("--key", key, "--key-id", "bad id"), "key_id"),
        (("--key", key, "--zenoh-connect", "tcp/10.0.0.1:7447"), "not loopback"),
    ]
    capsys.readouterr()
    for argv, expected in cases:
        assert run("engage", *argv) == 2, argv
        assert expected in capsys.readouterr().err, argv


@contextmanager
def answering_peer(vehicle: str, answer: str) -> Iterator[str]:
    """A Zenoh peer speaking the daemon's side of the protocol (a Status every 50 ms): a command on
    the engage key is answered as `answer` says: "pending" (then the state turns to engaged),
    "pending-forever" (re-arming, never engaged), "silent" (never named)."""
    results: list[CommandResult] = []
    state = ["disengaged"]

    def on_command(sample: zenoh.Sample) -> None:
        command = decode_command(sample.payload.to_bytes())
        if answer != "silent":
            reason = "re-arming the ECUs in their safe state (Enable=0), then engaging"
            results.append(
                CommandResult(
                    stamp=time.time(), key_id=command.key_id, counter=command.counter,
                    command=command.command, outcome="pending", reason=reason,
                )
            )  # fmt: skip

    def status(seq: int) -> Status:
        if results and answer == "pending" and seq % 4 == 3:
            state[0] = "engaged"
        reasons = ("SteeringStatus: ECU in its safe state",) if answer == "pending-forever" else ()
        return Status(stamp=time.time(), seq=seq, state=state[0], commands=tuple(results), reasons=reasons)

    with status_daemon(vehicle, statuses=status, subscribe={f"lvd/{vehicle}/engage": on_command}) as endpoint:
        yield endpoint


@pytest.mark.parametrize(
    ("answer", "rc", "expected"),
    [
        ("pending", 0, "engage accepted by the daemon: engaged after re-arming the ECUs"),
        ("pending-forever", 1, "then SteeringStatus: ECU in its safe state"),
        ("silent", 1, "did not answer it within 1 s"),
    ],
)
def test_engage_follows_a_pending_engage_and_times_out_without_an_answer(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], answer: str, rc: int, expected: str
) -> None:
    assert run("keygen", "--key-id", "op", "--dir", str(tmp_path)) == 0
    vehicle = f"t{uuid.uuid4().hex[:8]}"
    with answering_peer(vehicle, answer) as endpoint:
        argv = ("--key", str(tmp_path / "op.key"), "--vehicle", vehicle, "--zenoh-connect", endpoint, "--timeout", "1")
        assert run("engage", *argv) == rc
    captured = capsys.readouterr()
    assert expected in (captured.out if rc == 0 else captured.err)
