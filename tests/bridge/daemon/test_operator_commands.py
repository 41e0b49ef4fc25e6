"""The command gate: only commands signed by a configured key, for this vehicle on its own key,
fresh and not replayed pass; every refusal has its reason. The wall clock is the gate's parameter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from bridge.daemon.command_counters import CounterStore
from bridge.daemon.config import ConfigError, load_settings
from bridge.daemon.operator_commands import CommandGate
from tests.operator_keys import OperatorKey

VEHICLE = "car1"
KEY = f"lvd/{VEHICLE}/engage"
NOW = 1_766_534_400.0  # s since the UNIX epoch


def gate(key: OperatorKey, *more: OperatorKey) -> CommandGate:
    keys = {k.key_id: k.private.public_key() for k in (key, *more)}
    return CommandGate(VEHICLE, keys, max_validity_s=30.0, clock=lambda: NOW)


def signed(
    key: OperatorKey, counter: int, *, vehicle: str = VEHICLE, expires_in: float = 10.0, key_id: str | None = None
) -> bytes:
    """A command signed by `key`, expiring `expires_in` s after the gate's NOW."""
    return key.payload(vehicle, counter=counter, expires_at=NOW + expires_in, key_id=key_id)


def test_a_good_command_passes_once_and_its_replay_is_refused(operator_key: OperatorKey) -> None:
    g = gate(operator_key)
    payload = signed(operator_key, 5)
    verdict = g.check(KEY, payload)
    assert verdict.reason is None and verdict.command is not None and verdict.command.command == "engage"
    assert g.check(KEY, payload).reason == "replayed"
    assert g.check(KEY, signed(operator_key, 5)).reason == "replayed"  # same counter, new signature
    assert g.check(KEY, signed(operator_key, 4)).reason == "replayed"
    assert g.check(KEY, signed(operator_key, 6)).reason is None


def test_counters_are_per_key(operator_key: OperatorKey, tmp_path: Path) -> None:
    other = OperatorKey.create(tmp_path, "bob")
    g = gate(operator_key, other)
    assert g.check(KEY, signed(operator_key, 100)).reason is None
    assert g.check(KEY, signed(other, 1)).reason is None
    assert g.last_counter == {operator_key.key_id: 100, "bob": 1}


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"vehicle": "car2"}, "wrong_vehicle"),
        ({"vehicle": "*"}, "wrong_vehicle"),
        ({"expires_in": -0.5}, "expired"),
        ({"expires_in": 31.0}, "too_far_future"),
        ({"key_id": "mallory"}, "unknown_key"),
    ],
)
def test_refusals_by_reason(operator_key: OperatorKey, kw: dict[str, Any], reason: str) -> None:
    g = gate(operator_key)
    verdict = g.check(KEY, signed(operator_key, 1, **kw))
    assert verdict.reason == reason
    assert g.last_counter == {}  # a refused command uses no counter up


def test_wrong_signatures_and_wildcard_keys_are_refused(operator_key: OperatorKey, tmp_path: Path) -> None:
    g = gate(operator_key)
    impostor = OperatorKey.create(tmp_path, operator_key.key_id)  # same id, another key
    assert g.check(KEY, signed(impostor, 1)).reason == "bad_signature"
    for key in ("lvd/*/engage", "lvd/**", "lvd/car1/engage/x"):
        assert g.check(key, signed(operator_key, 2)).reason == "wildcard_key"
    assert g.check(KEY, b"engage").reason == "unsigned"
    assert g.check(KEY, b"x" * 5000).reason == "oversized"


def test_no_keys_configured_refuses_every_command(operator_key: OperatorKey) -> None:
    g = CommandGate(VEHICLE, {}, max_validity_s=30.0, clock=lambda: NOW)
    assert g.check(KEY, signed(operator_key, 1)).reason == "no_operator_keys"
    assert g.check(KEY, b"engage").reason == "unsigned"


def test_the_configuration_loads_keys_and_names_bad_ones(operator_key: OperatorKey, tmp_path: Path) -> None:
    settings = load_settings(overrides=(operator_key.override(inline=False),))
    assert settings.engage.public_keys() == {operator_key.key_id: operator_key.private.public_key()}
    assert load_settings(overrides=(operator_key.override(),)).engage.public_keys()
    with pytest.raises(ConfigError, match=r"engage\.operator_keys: .*operator key 'x'.*neither a raw Ed25519"):
        load_settings(overrides=(f'engage.operator_keys={{"x": "{tmp_path / "nope.pub"}"}}',))
    with pytest.raises(ConfigError, match=r"engage\.operator_keys\.bad id"):
        load_settings(overrides=(f'engage.operator_keys={{"bad id": "{operator_key.public_base64}"}}',))


# -- counters persisted across restarts (bridge/daemon/command_counters.py) ---------------------


def stored_gate(key: OperatorKey, path: Path) -> CommandGate:
    """A gate on the counter file at `path`, as a (re)started daemon builds it."""
    keys = {key.key_id: key.private.public_key()}
    return CommandGate(VEHICLE, keys, max_validity_s=30.0, clock=lambda: NOW, store=CounterStore(path))


def test_a_counter_accepted_before_a_restart_refuses_its_replay(operator_key: OperatorKey, tmp_path: Path) -> None:
    path = tmp_path / "state" / "operator-counters.json"
    first = stored_gate(operator_key, path)
    assert first.last_counter == {}  # no file: a fresh start
    engage = signed(operator_key, 7)
    assert first.check(KEY, engage).reason is None
    assert first.check(KEY, signed(operator_key, 3)).reason == "replayed"  # refused: nothing written
    restarted = stored_gate(operator_key, path)
    assert restarted.last_counter == {operator_key.key_id: 7}
    assert restarted.check(KEY, engage).reason == "replayed"
    assert restarted.check(KEY, signed(operator_key, 8)).reason is None
    assert stored_gate(operator_key, path).last_counter == {operator_key.key_id: 8}


def test_an_unreadable_counter_file_refuses_every_remote_command(operator_key: OperatorKey, tmp_path: Path) -> None:
    path = tmp_path / "operator-counters.json"
    path.write_text('{"version": 1, "counters": {"operator": 12')  # cut short (a full disk)
    g = stored_gate(operator_key, path)
    assert g.counters_error is not None and str(path) in g.counters_error
    for command in ("engage", "disengage"):
        payload = operator_key.payload(VEHICLE, command, counter=10**9, expires_at=NOW + 5)
        verdict = g.check(KEY, payload)
        assert (verdict.reason, verdict.detail) == ("counters_unreadable", g.counters_error)
    assert g.check(KEY, b"engage").reason == "unsigned"  # garbage is still named as such
    assert path.read_text().endswith("12")  # left for someone to look at


def test_an_engage_whose_counter_cannot_be_written_is_refused_a_disengage_obeyed(
    operator_key: OperatorKey, tmp_path: Path
) -> None:
    path = tmp_path / "operator-counters.json"
    (tmp_path / f".{path.name}.tmp").mkdir()  # the write's temporary file cannot be created
    g = stored_gate(operator_key, path)
    verdict = g.check(KEY, signed(operator_key, 1))
    assert (verdict.reason, verdict.detail) == ("counter_not_saved", f"{path}: Is a directory")
    assert g.check(KEY, operator_key.payload(VEHICLE, "disengage", counter=2, expires_at=NOW + 5)).reason is None
    assert g.check(KEY, signed(operator_key, 2)).reason == "replayed"  # used up, in memory at least
