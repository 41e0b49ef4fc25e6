"""The option spellings every `lvd` command shares, and the old ones still accepted for a release.

- `--vehicle NAME`: the `<vehicle>` chunk of the Zenoh keys (`lvd/<vehicle>/...`), everywhere;
  `--preset model-car|passenger-car`: the vehicle preset (was `--vehicle-preset`, and `--vehicle`
  where a command had no Zenoh name: `bench`, `ecu-sim`, `train`, `eval dagger`).
- `-o/--out DIR`: where a command writes (was `-o/--output` in places).
- `--zenoh-listen EP` / `--zenoh-connect EP` (was `--listen` / `--connect` in places).
- Lists are comma-separated (`--routes a,b`); space-separated words still work where they did.
- `-v/--verbose` (debug logging) and `-q/--quiet` (warnings and errors only, no progress output) on
  every command and subcommand, before or after its name (`lvd -q train all`, `lvd train all -q`).

An old spelling works as before and says once, on stderr, which one replaces it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from vehicle.params import PRESETS
from vehicle.progress import set_quiet


def _warn(parser: argparse.ArgumentParser, option: str | None, new: str) -> None:
    print(f"{parser.prog}: warning: {option} is deprecated, use {new}", file=sys.stderr)


class _Deprecated(argparse.Action):
    """An old spelling of an option: stores (or appends, with `append`) as the new one does, with a
    line on stderr."""

    def __init__(self, option_strings: Sequence[str], dest: str, *, new: str, append: bool = False, **kw: Any) -> None:
        self.new = new
        self.append = append
        super().__init__(option_strings, dest, **kw)

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option: str | None = None
    ) -> None:
        _warn(parser, option, self.new)
        if self.append:
            values = [*(getattr(namespace, self.dest, None) or []), values]
        setattr(namespace, self.dest, values)


def _old(parser: argparse.ArgumentParser | Any, old: str, dest: str, new: str, **kw: Any) -> None:
    parser.add_argument(old, dest=dest, action=_Deprecated, new=new, help=argparse.SUPPRESS, **kw)


class _Store(argparse._StoreAction):
    """A store whose old option strings (`old`) say they are deprecated when used."""

    def __init__(self, option_strings: Sequence[str], dest: str, *, old: Sequence[str] = (), **kw: Any) -> None:
        self.old = tuple(old)
        super().__init__(option_strings, dest, **kw)

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option: str | None = None
    ) -> None:
        if option in self.old:
            _warn(parser, option, "-o/--out")
        super().__call__(parser, namespace, values, option)


def add_out(parser: argparse.ArgumentParser | Any, *, help: str, old_output: bool = True, **kw: Any) -> None:
    """`-o/--out DIR` (and the old `--output`: one action, so a required one is satisfied by either)."""
    names = ["-o", "--out", *(["--output"] if old_output else [])]
    parser.add_argument(*names, dest="out", action=_Store, old=names[2:], help=help, **kw)


def add_preset(
    parser: argparse.ArgumentParser | Any,
    *,
    default: str | None,
    auto: bool = False,
    old_vehicle: bool = False,
    help: str = "the vehicle preset",
) -> None:
    """`--preset NAME` (and the old `--vehicle-preset`; with `old_vehicle` the old `--vehicle`,
    where that named the preset)."""
    choices = [*(["auto"] if auto else []), *sorted(PRESETS)]
    parser.add_argument("--preset", dest="preset", choices=choices, default=default, help=help)
    _old(parser, "--vehicle-preset", "preset", "--preset", choices=choices)
    if old_vehicle:
        _old(parser, "--vehicle", "preset", "--preset", choices=choices)


def add_zenoh_endpoints(
    parser: argparse.ArgumentParser | Any,
    *,
    listen_help: str | None,
    connect_help: str | None,
    repeat: bool = True,
) -> None:
    """`--zenoh-listen EP` and `--zenoh-connect EP` (each unless its help is None; and the old
    `--listen` / `--connect`), repeatable with `repeat`."""
    for name, old, dest, text in (
        ("--zenoh-listen", "--listen", "zenoh_listen", listen_help),
        ("--zenoh-connect", "--connect", "zenoh_connect", connect_help),
    ):
        if text is not None:
            parser.add_argument(name, dest=dest, action="append" if repeat else "store", default=None, help=text)
            _old(parser, old, dest, name, append=repeat)


def comma_list(value: str) -> list[str]:
    """`a,b,c` (one word of a list option) as its items; empty items dropped."""
    return [item for item in (part.strip() for part in value.split(",")) if item]


def add_list(parser: argparse.ArgumentParser | Any, *names: str, help: str, **kw: Any) -> None:
    """A list option: `--x a,b` or `--x a b` (each word split at commas), given once or more."""
    parser.add_argument(*names, type=comma_list, nargs="+", action=_Flatten, help=help, **kw)


class _Flatten(argparse.Action):
    """Collects the words' items into one flat list (over repeats too)."""

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option: str | None = None
    ) -> None:
        current = getattr(namespace, self.dest, None)
        items = [item for word in values for item in word]
        setattr(namespace, self.dest, [*(current or []), *items])


def add_verbosity(parser: argparse.ArgumentParser) -> None:
    """`-v/--verbose` and `-q/--quiet` on `parser` and on every subcommand under it, at any depth.

    Only the top parser has the defaults (False): the subcommands' are SUPPRESS, so a subparser that
    is not given the flag leaves the namespace alone instead of resetting `lvd -v run` to False
    (argparse copies a subparser's defaults over the parent's). Call it once the subcommands exist."""
    _verbosity(parser, default=False)
    for sub in _subcommands(parser):
        _walk(sub)


def _walk(parser: argparse.ArgumentParser) -> None:
    _verbosity(parser, default=argparse.SUPPRESS)
    for sub in _subcommands(parser):
        _walk(sub)


def _verbosity(parser: argparse.ArgumentParser, *, default: Any) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-v", "--verbose", action="store_true", default=default, help="debug logging")
    group.add_argument(
        "-q", "--quiet", action="store_true", default=default, help="warnings and errors only, no progress output"
    )


def _subcommands(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parsers of `parser`'s subcommands (each once: an alias names the same parser)."""
    found: dict[int, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found.setdefault(id(sub), sub)
    return list(found.values())


def apply_verbosity(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """After parsing: -v with -q at different levels (`lvd -v run -q`) is the error it is in one
    parser; -q silences the progress reporters (vehicle.progress). Logging is the caller's."""
    if args.verbose and args.quiet:
        parser.error("argument -q/--quiet: not allowed with argument -v/--verbose")
    set_quiet(args.quiet)
