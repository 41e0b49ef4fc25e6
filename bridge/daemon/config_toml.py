"""The daemon's configuration as TOML: the effective one (`lvd run --check-config --format toml`) and
the commented example of every key (deploy/config.example.toml, generated from the models' field
descriptions so that it cannot drift: `python -m bridge.daemon.config_toml > deploy/config.example.toml`).

A minimal writer of our own: neither tomli_w nor tomlkit is among the locked dependencies, and the
settings hold only scalars, lists and string-keyed tables. TOML has no null: a key whose value is
None is written as a comment (`# key = null`), so the file loads back to the default, which is None
for all such keys but a few that default to a value (`health.route_stale_s`: pass None on the
command line, `--set health.route_stale_s=null`).
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo

from bridge.daemon.config import DaemonSettings, _defaults, settings_json

BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
HEADER = """\
# The configuration of `lvd run`: every key with its default (`lvd run --config FILE`; the
# environment, LVD_<SECTION>__<KEY>, and the command line override it). Keys unset (null) by
# default are commented out: TOML has no null. Generated from the settings' field descriptions:
#   python -m bridge.daemon.config_toml > deploy/config.example.toml
"""


class Commented(str):
    """A value the example shows commented out (its default depends on the machine)."""


def _key(name: str) -> str:
    return name if BARE_KEY.match(name) else json.dumps(name)


def _value(value: Any) -> str:
    """One TOML value (inline tables and arrays for the free-form dicts and the lists)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # 1e-05, 0.5: valid TOML floats
    if isinstance(value, str):
        return json.dumps(value)  # JSON's escapes are TOML's basic-string escapes
    if isinstance(value, Path):
        return json.dumps(str(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        items = [f"{_key(k)} = {_value(v)}" for k, v in value.items() if v is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    raise TypeError(f"no TOML value for {value!r}")


def _is_section(field: FieldInfo) -> type[BaseModel] | None:
    kind = field.annotation
    return kind if isinstance(kind, type) and issubclass(kind, BaseModel) else None


def _lines(model: type[BaseModel], data: Mapping[str, Any], path: str, comments: bool) -> Iterator[str]:
    """A table's keys (its scalars first: TOML puts a table's keys before its sub-tables), then its
    sections, each with its header."""
    sections = []
    for name, field in model.model_fields.items():
        sub = _is_section(field)
        if sub is not None:
            sections.append((name, field, sub))
            continue
        value = data.get(name)
        if comments:
            yield f"# {_comment(field)}"
        if value is None or isinstance(value, Commented):
            yield f"# {_key(name)} = {value or 'null'}"
        else:
            yield f"{_key(name)} = {_value(value)}"
    for name, field, sub in sections:
        yield ""
        if comments:
            yield f"# {_comment(field, sub)}"
        dotted = f"{path}.{_key(name)}" if path else _key(name)
        yield f"[{dotted}]"
        yield from _lines(sub, data.get(name) or {}, dotted, comments)


def _comment(field: FieldInfo, model: type[BaseModel] | None = None) -> str:
    """The field's description on one line (a section without one: its model's docstring's first line)."""
    text = field.description
    if not text and model is not None:
        text = (model.__doc__ or "").strip().split("\n")[0]
    return " ".join((text or "").split())


def settings_toml(settings: DaemonSettings) -> str:
    """The effective configuration as TOML that `lvd run --config` reads back to the same settings."""
    return "\n".join(_lines(DaemonSettings, settings_json(settings), "", comments=False)) + "\n"


def example_toml() -> str:
    """deploy/config.example.toml: every key, its default and a comment; defaults that depend on the
    machine (the weight files' absolute paths) are commented out: their default applies."""
    data = json.loads(json.dumps(_defaults(), default=str))
    for kind in ("lvd", "pilotnet"):
        data["models"][f"{kind}_weights"] = Commented(json.dumps(f"models/{kind}.pt"))
    return HEADER + "\n" + "\n".join(_lines(DaemonSettings, data, "", comments=True)) + "\n"


if __name__ == "__main__":
    sys.stdout.write(example_toml())
