"""The training report's plots again from the checkpoints a `lvd train all` run left in its work
folder (`imitation.ckpt`, `qlearn.ckpt`, `pilotnet.ckpt`; each optional), without training:

    python -m perception.train.replot WORK OUT

writes OUT/losses.png and OUT/c_pred_vs_true.png (`perception.train.report_plots`). The markdown is
left alone: its figures come from the run itself.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from perception.train.checkpoint import read_checkpoint
from perception.train.imitation import EpochRecord, ImitationResult
from perception.train.pilotnet import PilotNetResult
from perception.train.q_learning import QResult
from perception.train.report import TrainingSummary, write_plots


def imitation_result(ckpt: dict[str, Any]) -> ImitationResult:
    """The plot inputs an imitation checkpoint holds: history, step losses, validation c."""
    return ImitationResult(
        history=[EpochRecord(**r) for r in ckpt.get("history", [])],
        step_losses=list(ckpt.get("step_losses", [])),
        val_c_true=list(ckpt.get("val_c_true", [])),
        val_c_pred=list(ckpt.get("val_c_pred", [])),
        val_routes=list(ckpt.get("val_routes", [])),
    )


def pilotnet_result(ckpt: dict[str, Any]) -> PilotNetResult:
    return PilotNetResult(
        train_loss=list(ckpt.get("train_loss", [])),
        val_mae=list(ckpt.get("val_mae", [])),
        val_speed_mae=list(ckpt.get("val_speed_mae", [])),
        val_loss=list(ckpt.get("val_loss", [])),
        best_epoch=int(ckpt.get("best_epoch", 0)),
        step_losses=list(ckpt.get("step_losses", [])),
    )


def q_result(ckpt: dict[str, Any]) -> QResult:
    return QResult(
        losses=list(ckpt.get("losses", [])),
        episode_returns=list(ckpt.get("episode_returns", [])),
        episode_outcomes=list(ckpt.get("episode_outcomes", [])),
        updates=int(ckpt.get("updates", 0)),
        target_syncs=int(ckpt.get("target_syncs", 0)),
    )


def summary_from_checkpoints(work: Path) -> TrainingSummary:
    """A summary holding what the plots need from the checkpoints found in `work`."""
    summary = TrainingSummary(command=f"replot {work}", seed=0)
    if (work / "imitation.ckpt").exists():
        summary.imitation = imitation_result(read_checkpoint(work / "imitation.ckpt"))
    if (work / "qlearn.ckpt").exists():
        summary.qlearn = q_result(read_checkpoint(work / "qlearn.ckpt"))
    if (work / "pilotnet.ckpt").exists():
        summary.pilotnet = pilotnet_result(read_checkpoint(work / "pilotnet.ckpt"))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.train.replot", description=__doc__.split("\n\n")[0])
    parser.add_argument("work", type=Path, help="the training run's work folder (its *.ckpt)")
    parser.add_argument("out", type=Path, help="where the PNGs go (e.g. docs/training)")
    args = parser.parse_args(argv)
    summary = summary_from_checkpoints(args.work)
    if summary.imitation is None and summary.qlearn is None and summary.pilotnet is None:
        print(f"no imitation.ckpt, qlearn.ckpt or pilotnet.ckpt in {args.work}", file=sys.stderr)
        return 1
    for name in write_plots(summary, args.out):
        print(args.out / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
