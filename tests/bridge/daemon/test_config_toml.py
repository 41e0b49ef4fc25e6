"""deploy/config.example.toml holds every configuration key with its default and a comment, and
`lvd run --check-config --format toml` prints a configuration that loads back to the same one."""

from __future__ import annotations

import contextlib
import io
import json
import re
import tomllib
from pathlib import Path

import pytest
from pydantic import BaseModel

from bridge.cli.main import main
from bridge.daemon.config import DaemonSettings, load_settings, settings_json
from bridge.daemon.config_toml import example_toml

EXAMPLE = Path(__file__).resolve().parents[3] / "deploy" / "config.example.toml"
COMMENTED_KEY = re.compile(r"^# ([A-Za-z0-9_-]+) = ")  # a key unset by default, shown commented out


def _fields(model: type[BaseModel], prefix: str = "") -> set[str]:
    """Every settings key as a dotted path (the sections' keys, not the sections)."""
    keys: set[str] = set()
    for name, field in model.model_fields.items():
        kind = field.annotation
        if isinstance(kind, type) and issubclass(kind, BaseModel):
            keys |= _fields(kind, f"{prefix}{name}.")
        else:
            keys.add(prefix + name)
    return keys


def _file_keys(text: str) -> set[str]:
    """The keys the file sets or shows commented out, as dotted paths."""
    section, keys = "", set()
    for line in text.splitlines():
        if line.startswith("["):
            section = line.strip("[]") + "."
        elif m := COMMENTED_KEY.match(line):
            keys.add(section + m.group(1))
        elif "=" in line and not line.startswith("#"):
            keys.add(section + line.split("=", 1)[0].strip())
    return keys


def test_the_example_has_every_key_and_no_other() -> None:
    text = EXAMPLE.read_text()
    found, known = _file_keys(text), _fields(DaemonSettings)
    assert not known - found, f"keys missing from {EXAMPLE.name}: {sorted(known - found)}"
    assert not found - known, f"keys in {EXAMPLE.name} the settings do not know: {sorted(found - known)}"
    # each key and section under its one-line comment; the file is today's generated one
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line and not line.startswith("#"):
            assert lines[i - 1].startswith("# ") and len(lines[i - 1]) > 3, f"no comment above {line!r}"
    assert text == example_toml(), "regenerate: python -m bridge.daemon.config_toml > deploy/config.example.toml"


def test_the_example_loads_as_the_defaults() -> None:
    assert load_settings(EXAMPLE) == load_settings()


def _cli(*words: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(words))
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("policy", ["dwa-nmpc", "lvd-nmpc"])
def test_check_config_as_toml_loads_back_and_json_is_the_default(tmp_path: Path, policy: str) -> None:
    sets = ["can.channel=vcan0", 'can.options={"receive_own_messages": false, "a key": "x"}', "mpc.osqp_eps_rel=1e-06"]
    words = ["run", "--config", str(EXAMPLE), "--check-config", "--policy", policy]
    words += [word for text in sets for word in ("--set", text)]
    rc, toml_text, err = _cli(*words, "--format", "toml")
    assert rc == 0, err
    tomllib.loads(toml_text)
    written = tmp_path / "effective.toml"
    written.write_text(toml_text)
    expected = load_settings(EXAMPLE, sets, {"policy": policy})
    assert load_settings(written) == expected
    rc, json_text, _ = _cli(*words)
    assert rc == 0 and json.loads(json_text) == settings_json(expected)


def test_check_config_refuses_an_unknown_format() -> None:
    with pytest.raises(SystemExit) as exit_info, contextlib.redirect_stderr(io.StringIO()) as err:
        main(["run", "--check-config", "--format", "yaml"])
    assert exit_info.value.code == 2 and "invalid choice: 'yaml'" in err.getvalue()
