"""The Zenoh session settings of a command-line client (`lvd engage`, `lvd status`): the `[zenoh]`
table of a configuration file (`--config`, TOML or JSON as the daemon's: mutual TLS in a secured
deployment, docs/security.md), with `--zenoh-connect` replacing its endpoints."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from bridge.daemon.config import read_config_file
from bridge.zenoh.session import ZenohSettings


def client_settings(
    config: Path | None,
    connect: Sequence[str] | None,
    *,
    default_connect: str,
    mode: Literal["peer", "client"],
) -> ZenohSettings:
    """`mode` unless the file names one; ValueError (ConfigError, ValidationError) saying what is wrong."""
    table: dict[str, Any] = {"mode": mode}
    if config is not None:
        section = read_config_file(config).get("zenoh", {})
        if not isinstance(section, dict):
            raise ValueError(f"config file {config}: [zenoh] must be a table")
        table |= section
    if connect or not table.get("connect"):
        table["connect"] = list(connect or [default_connect])
    return ZenohSettings(**table)
