"""The counter file of the signed operator commands: written atomically and durably, read back;
a missing file is a fresh start, anything else that does not validate an error naming it."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from bridge.daemon.command_counters import CounterFileError, CounterStore


def test_counters_are_written_atomically_and_read_back(tmp_path: Path) -> None:
    store = CounterStore(tmp_path / "state" / "operator-counters.json")
    assert store.load() == {}
    store.save({"alice": 1_766_534_400_123_456, "bob": 3})
    store.save({"alice": 1_766_534_400_123_457, "bob": 3})
    assert store.load() == {"alice": 1_766_534_400_123_457, "bob": 3}
    assert json.loads(store.path.read_text()) == {"version": 1, "counters": {"alice": 1_766_534_400_123_457, "bob": 3}}
    assert [p.name for p in store.path.parent.iterdir()] == ["operator-counters.json"]  # no temporary left
    assert stat.S_IMODE(store.path.stat().st_mode) == 0o600


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("", "<root>: Invalid JSON"),
        ('{"version": 1, "counters": {"alice": 5}', "<root>: Invalid JSON"),
        ("[]", "<root>: Input should be an object"),
        ('{"version": 2, "counters": {}}', "version: Input should be 1"),
        ('{"version": 1, "counters": {"alice": 0}}', "counters.alice: Input should be greater than or equal to 1"),
        ('{"version": 1, "counters": {"alice": "5"}}', "counters.alice: Input should be a valid integer"),
        ('{"version": 1, "counters": {"bad id": 5}}', "counters.bad id.[key]: String should match pattern"),
        ('{"version": 1, "counters": {}, "more": 1}', "more: Extra inputs are not permitted"),
    ],
)
def test_a_file_that_does_not_validate_is_an_error_naming_it(tmp_path: Path, text: str, where: str) -> None:
    store = CounterStore(tmp_path / "operator-counters.json")
    store.path.write_text(text)
    with pytest.raises(CounterFileError) as caught:
        store.load()
    assert str(caught.value).startswith(f"{store.path}: not a counter file ({where}")


def test_a_file_that_does_not_read_is_an_error_naming_it(tmp_path: Path) -> None:
    store = CounterStore(tmp_path / "operator-counters.json")
    store.path.mkdir()  # a directory where the file should be
    with pytest.raises(CounterFileError, match=r"operator-counters\.json: Is a directory"):
        store.load()
    with pytest.raises(IsADirectoryError):
        store.save({"alice": 1})
