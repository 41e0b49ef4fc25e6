"""`lvd import nuscenes --dataroot DIR --version v1.0-mini -o OUT`.

The `lvd` CLI (bridge/cli/main.py) wires this in with

    add_import_commands(sub)                    # in build_parser(), `sub` = its subparsers
    if args.command == "import":                # in main(), before the asyncio runners
        return run_import_command(args)

Until then: `python -m replay.log.import_cli import nuscenes --dataroot DIR -o OUT`.
Exit codes: 0 all converted; 1 converted, but some images were missing or unreadable (skipped);
2 the dataset could not be read (missing table or folder, unknown scene) or the output failed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from bridge.cli.conventions import add_out
from replay.log.cli_support import run_subcommand, standalone_main
from replay.log.nuscenes import NuScenesError, import_nuscenes


def _scenes(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give at least one scene name")
    return names


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def add_import_commands(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `import` command (with `nuscenes`) to an argparse subparsers object."""
    parser: argparse.ArgumentParser = subparsers.add_parser("import", help="convert datasets into lvd logs")
    sub = parser.add_subparsers(dest="import_command", required=True)
    nu = sub.add_parser("nuscenes", help="nuScenes scenes -> one MCAP run directory each (ego poses, route, CAM_FRONT)")
    nu.add_argument("--dataroot", required=True, help="the folder holding the version folder (e.g. v1.0-mini/)")
    nu.add_argument("--version", default="v1.0-mini", help="dataset version folder (default v1.0-mini)")
    add_out(nu, required=True, help="directory for the run directories")
    nu.add_argument("--scenes", type=_scenes, default=None, help="comma-separated scene names (default: all)")
    nu.add_argument("--keyframes-only", action="store_true", help="only the 2 Hz key-frame images")
    nu.add_argument("--max-frames", type=_positive, default=None, help="at most this many images per scene")
    nu.set_defaults(import_handler=_nuscenes)
    return parser


def run_import_command(args: argparse.Namespace) -> int:
    """Run a parsed `import ...` command (exit codes in the module docstring)."""
    return run_subcommand(args, "import", (NuScenesError, OSError))


def _nuscenes(args: argparse.Namespace) -> int:
    results = import_nuscenes(
        args.dataroot,
        args.version,
        args.out,
        scenes=args.scenes,
        keyframes_only=args.keyframes_only,
        max_frames=args.max_frames,
    )
    bad = sum(r.bad_images for r in results)
    frames = sum(r.frames for r in results)
    print(
        f"imported {len(results)} scene(s): {frames} frames, {sum(r.poses for r in results)} poses"
        + (f"; {bad} image(s) missing or unreadable, skipped" if bad else "")
    )
    return 1 if bad else 0


def main(argv: Sequence[str] | None = None) -> int:
    return standalone_main("LVD-NMPC dataset import", add_import_commands, run_import_command, argv)


if __name__ == "__main__":
    sys.exit(main())
