"""The training report's plots: robust curvature axes, the MAE on the plot, labelled loss curves,
and the plots rebuilt from checkpoints."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from perception.train.checkpoint import write_checkpoint
from perception.train.imitation import EpochRecord, ImitationResult
from perception.train.pilotnet import PilotNetResult
from perception.train.replot import main, summary_from_checkpoints
from perception.train.report_plots import LOSS_UNIT, curvature_figure, curvature_scatter, losses_figure, write_plots


def _labels(n: int = 1000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    true = rng.normal(0.0, 0.01, n)
    true[:5] = [2.0, -3.0, 1.5, 2.5, -1.0]  # label outliers, 100x the bulk
    return true, true + rng.normal(0.0, 0.002, n)


def test_curvature_axes_follow_the_bulk_not_the_outliers() -> None:
    true, pred = _labels()
    sc = curvature_scatter(list(true), list(pred), mean_mae=0.5)
    assert sc is not None
    assert -0.06 < sc.lo < -0.02 and 0.02 < sc.hi < 0.06  # the bulk's +-2.5 sigma, not +-3 1/m
    assert int(sc.clipped.sum()) >= 5 and sc.clipped[:5].all()
    assert sc.true.min() >= sc.lo and sc.pred.max() <= sc.hi  # drawn on the border
    assert sc.mae == pytest.approx(float(np.mean(np.abs(pred - true))))  # over every point, unclipped
    assert sc.mean_mae == 0.5
    assert curvature_scatter([np.nan], [0.0]) is None


def test_curvature_figure_prints_both_maes_and_the_clipped_count() -> None:
    true, pred = _labels()
    sc = curvature_scatter(list(true), list(pred))
    assert sc is not None
    fig = curvature_figure(sc)
    (ax,) = fig.axes
    texts = " ".join(t.get_text() for t in ax.texts)
    assert f"{sc.mae:.5f}" in texts and f"{sc.mean_mae:.5f}" in texts and "1/m" in texts
    assert f"{int(sc.clipped.sum())} (" in ax.get_title() and "outside" in ax.get_title()
    assert ax.get_xlim() == pytest.approx((sc.lo, sc.hi)) and "[1/m]" in ax.get_xlabel()
    plt.close(fig)


def test_loss_panels_have_units_labels_and_legends() -> None:
    im = ImitationResult(
        history=[EpochRecord(e, 1.0, 0.9, 0.01, 0.1, 0.02, 0.2, 1.0) for e in (1, 2)],
        step_losses=list(np.linspace(3.0, 1.0, 100)),
    )
    pn = PilotNetResult(step_losses=[20.0] + [1.0] * 99, val_loss=[1.2, 0.9])  # an early spike
    fig = losses_figure(im, None, pn)
    assert len(fig.axes) == 2  # no empty panel for the Q-learning that did not run
    for ax in fig.axes:
        assert ax.get_ylabel() == LOSS_UNIT and ax.get_xlabel()
        legend = ax.get_legend()
        assert legend is not None and "validation" in [t.get_text() for t in legend.get_texts()]
    assert fig.axes[1].get_ylim()[1] < 20.0  # the spike does not set the scale
    plt.close(fig)


def test_plots_rebuilt_from_checkpoints(tmp_path: Path) -> None:
    true, pred = _labels(200)
    record = EpochRecord(1, 1.0, 0.9, 0.01, 0.1, 0.02, 0.2, 1.0).__dict__
    write_checkpoint(
        tmp_path / "imitation.ckpt",
        {"history": [record], "step_losses": [2.0, 1.5, 1.0], "val_c_true": list(true), "val_c_pred": list(pred)},
    )
    write_checkpoint(tmp_path / "pilotnet.ckpt", {"step_losses": [1.0, 0.5], "val_loss": [0.6], "best_epoch": 1})
    summary = summary_from_checkpoints(tmp_path)
    assert summary.imitation is not None and summary.imitation.history[0].mean_mae_c == 0.02
    assert summary.pilotnet is not None and summary.qlearn is None
    assert main([str(tmp_path), str(tmp_path / "out")]) == 0
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"losses.png", "c_pred_vs_true.png"}
    assert main([str(tmp_path / "out"), str(tmp_path / "none")]) == 1  # no checkpoints there


def test_write_plots_without_validation_predictions(tmp_path: Path) -> None:
    assert write_plots(ImitationResult(step_losses=[1.0, 0.5]), None, None, tmp_path) == ["losses.png"]
