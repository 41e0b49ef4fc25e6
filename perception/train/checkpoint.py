"""Training checkpoints on disk (imitation, Q-learning, PilotNet)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch


def write_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """`torch.save` into PATH.tmp beside it, then rename onto PATH: never a half-written checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint written by `write_checkpoint` (ours: unpickled in full, on the CPU)."""
    ckpt: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=False)
    return ckpt
