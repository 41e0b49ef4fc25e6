"""`lvd keygen` and the argument checks of `lvd engage` (the daemon's answers:
tests/security/test_signed_engage.py)."""

from __future__ import annotations

import argparse
import stat
from pathlib import Path

import pytest

from bridge.cli.engage import add_engage_commands, run_engage_command
from bridge.daemon.config import load_settings
from bridge.wire.signed import load_private_key, public_key_base64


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
        (("--key", key, "--connect", "tcp/10.0.0.1:7447"), "not loopback"),
    ]
    capsys.readouterr()
    for argv, expected in cases:
        assert run("engage", *argv) == 2, argv
        assert expected in capsys.readouterr().err, argv
