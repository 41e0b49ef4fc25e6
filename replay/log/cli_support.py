"""What replay's `lvd` command groups (`log`, `import`, `replay`) share: running a parsed
subcommand with its errors as exit code 2, and each module's stand-alone `main`."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from bridge.cli.conventions import add_verbosity, apply_verbosity


def run_subcommand(args: argparse.Namespace, group: str, errors: tuple[type[Exception], ...]) -> int:
    """Run the handler that group `group`'s parser left in `args.<group>_handler`; one of `errors`
    is printed as `lvd <group> <subcommand>: error: ...` and gives exit code 2."""
    try:
        result: int = getattr(args, f"{group}_handler")(args)
        return result
    except BrokenPipeError:
        raise  # the reader went away: `lvd` ends quietly (bridge.cli.main), this is no error of the log
    except errors as exc:
        print(f"lvd {group} {getattr(args, f'{group}_command')}: error: {exc}", file=sys.stderr)
        return 2


def standalone_main(
    description: str,
    add_commands: Callable[[Any], argparse.ArgumentParser],
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None,
) -> int:
    """A command group as its own program (`python -m ...`, the tests): parse, log warnings, run."""
    parser = argparse.ArgumentParser(prog="lvd", description=description)
    add_commands(parser.add_subparsers(dest="command", required=True))
    add_verbosity(parser)
    args = parser.parse_args(argv)
    apply_verbosity(parser, args)
    level = logging.DEBUG if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    return run(args)
