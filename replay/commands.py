"""replay's `lvd` subcommands (registered in pyproject.toml under `lvd.commands`)."""

from __future__ import annotations

from bridge.cli.registry import LazyCommand

COMMANDS = (
    LazyCommand("replay.log.cli", "add_log_commands", "run_log_command", ("log",),
                "inspect, repair and export MCAP logs"),
    LazyCommand("replay.play.cli", "add_replay_commands", "run_replay_command", ("replay",),
                "play logs on Zenoh, re-run them offline, compare logs"),
    LazyCommand("replay.eval.cli", "add_eval_commands", "run_eval_command", ("eval",),
                "the paper's Table I in our simulator; offline evaluation"),
    LazyCommand("replay.log.import_cli", "add_import_commands", "run_import_command", ("import",),
                "import datasets (nuScenes)"),
    LazyCommand("replay.train_cli", "add_train_commands", "run_train_command", ("train",),
                "train the LVD network and PilotNet"),
)  # fmt: skip
