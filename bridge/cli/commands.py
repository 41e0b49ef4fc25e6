"""bridge's `lvd` subcommands (registered in pyproject.toml under `lvd.commands`)."""

from __future__ import annotations

from bridge.cli.registry import LazyCommand

COMMANDS = (
    LazyCommand("bridge.cli.run", "add_run_commands", "run_run_command", ("run", "demo"),
                "the vehicle daemon | the closed-loop demo", can=True),
    LazyCommand("bridge.cli.engage", "add_engage_commands", "run_engage_command", ("engage", "keygen"),
                "ask a running daemon to engage, signed with an operator key | write an operator key pair"),
    LazyCommand("bridge.cli.status", "add_status_command", "run_status_command", ("status",),
                "live health of a running daemon"),
    LazyCommand("bridge.cli.sim", "add_sim_commands", "run_sim_command", ("sim",), "the simulated vehicle", can=True),
)  # fmt: skip
