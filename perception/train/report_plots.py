"""The training report's PNG plots (matplotlib, Agg backend): the loss curves of every stage that ran
and the imitation's predicted vs true curvature c on the validation episodes.

Every loss is dimensionless: imitation's Huber on the curvature error in units of `c_unit`, the
binary cross-entropy on w and the cross-entropy of the candidate scores (nats); the Q-learning TD
loss (Huber, score units); PilotNet's MSE over the labels' variance (1: the mean predictor).

The curvature plot's axes span the true labels' `ROBUST_PERCENTILES` with a margin, so a few
outlying labels do not squeeze the bulk into a line; points outside are drawn on the border
(crosses) and counted in the title. The network's MAE and the mean predictor's are printed on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from perception.train.imitation import ImitationResult
from perception.train.pilotnet import PilotNetResult
from perception.train.q_learning import QResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FloatArray = NDArray[np.float64]
ROBUST_PERCENTILES = (1.0, 99.0)  # of the true labels: the c plot's axis range before its margin
MARGIN = 0.15  # of that range, either side
DPI = 80
LOSS_UNIT = "loss (dimensionless)"


@dataclass(frozen=True)
class CurvatureScatter:
    """What the c plot shows: the axis range (1/m, both axes), the points clipped into it, how
    many were clipped, and the MAE of the network and of the mean predictor (1/m)."""

    lo: float
    hi: float
    true: FloatArray
    pred: FloatArray
    clipped: NDArray[np.bool_]
    mae: float
    mean_mae: float


def curvature_scatter(
    true: Sequence[float], pred: Sequence[float], mean_mae: float | None = None
) -> CurvatureScatter | None:
    """The c plot's content from the validation labels and predictions (pairs with a non-finite
    value dropped); `mean_mae`: the mean predictor's MAE as training measured it (predicting the
    training labels' mean), else that of predicting the validation labels' mean. None: no pairs."""
    t, p = np.asarray(true, dtype=float), np.asarray(pred, dtype=float)
    keep = np.isfinite(t) & np.isfinite(p)
    t, p = t[keep], p[keep]
    if not len(t):
        return None
    lo, hi = (float(v) for v in np.percentile(t, ROBUST_PERCENTILES))
    span = hi - lo if hi > lo else max(abs(hi), 1e-3)
    lo, hi = lo - MARGIN * span, hi + MARGIN * span
    clipped = (t < lo) | (t > hi) | (p < lo) | (p > hi)
    base = float(np.mean(np.abs(t - np.mean(t)))) if mean_mae is None else mean_mae
    return CurvatureScatter(
        lo, hi, np.clip(t, lo, hi), np.clip(p, lo, hi), clipped, float(np.mean(np.abs(p - t))), base
    )


def _agg() -> None:
    """matplotlib on the Agg backend (files only; imported when a plot is made)."""
    import matplotlib

    matplotlib.use("Agg")


def _smooth(values: Sequence[float], k: int) -> FloatArray:
    v = np.asarray(values, dtype=float)
    if len(v) < k or k <= 1:
        return v
    out: FloatArray = np.convolve(v, np.ones(k) / k, mode="valid")
    return out


def _loss_curve(ax: Axes, losses: Sequence[float], k: int, title: str, xlabel: str) -> None:
    """One loss panel: every value faint, their k-point moving mean drawn at its centre; the y axis
    ends a little above the values' 99th percentile and the moving mean (early spikes clipped)."""
    v = np.asarray(losses, dtype=float)
    sm = _smooth(losses, k)
    finite = v[np.isfinite(v)]
    top = max(float(np.percentile(finite, 99.0)), float(np.nanmax(sm))) * 1.05 if len(finite) else None
    clipped = top is not None and float(np.max(finite)) > top
    ax.plot(v, alpha=0.3, label="per step" + (" (y axis clipped at its 99th percentile)" if clipped else ""))
    ax.plot(np.arange(len(sm)) + k // 2, sm, label=f"moving mean ({k})")
    if clipped:
        ax.set_ylim(top=top)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(LOSS_UNIT)
    ax.grid(True, alpha=0.3)


def _per_epoch(ax: Axes, steps: int, values: Sequence[float], label: str) -> None:
    """Per-epoch values at the step that ended each epoch."""
    if values and steps:
        per_epoch = steps / len(values)
        ax.plot([per_epoch * (i + 1) for i in range(len(values))], list(values), "o-", label=label)


def losses_figure(imitation: ImitationResult | None, qlearn: QResult | None, pilotnet: PilotNetResult | None) -> Figure:
    """The loss panels of the stages that ran (a Figure; one empty panel saying so where none did)."""
    _agg()
    import matplotlib.pyplot as plt

    panels: list[str] = []
    if imitation is not None and imitation.step_losses:
        panels.append("imitation")
    if qlearn is not None and qlearn.losses:
        panels.append("q")
    if pilotnet is not None and pilotnet.step_losses:
        panels.append("pilotnet")
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(5 * max(1, len(panels)), 4), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=False):
        if panel == "imitation" and imitation is not None:
            _loss_curve(ax, imitation.step_losses, 25, "imitation: Huber(c / c_unit) + BCE(w) + CE(scores)",
                        "training step (batch)")  # fmt: skip
            _per_epoch(ax, len(imitation.step_losses), [r.val_loss for r in imitation.history], "validation")
        elif panel == "q" and qlearn is not None:
            _loss_curve(ax, qlearn.losses, 50, "Q-learning: TD loss (Huber, score units)", "update")
        elif panel == "pilotnet" and pilotnet is not None:
            _loss_curve(ax, pilotnet.step_losses, 25, "PilotNet: MSE / label variance (steer + speed)",
                        "training step (batch)")  # fmt: skip
            _per_epoch(ax, len(pilotnet.step_losses), pilotnet.val_loss, "validation")
        ax.legend(fontsize=8)
    if not panels:
        axes[0][0].set_title("no training losses recorded")
        axes[0][0].set_axis_off()
    fig.tight_layout()
    return fig


def curvature_figure(scatter: CurvatureScatter) -> Figure:
    """Predicted vs true c (a Figure) on the robust axes of `scatter`."""
    _agg()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    inside = ~scatter.clipped
    ax.scatter(scatter.true[inside], scatter.pred[inside], s=3, alpha=0.3, label="validation frame")
    n_out = int(scatter.clipped.sum())
    if n_out:
        ax.scatter(scatter.true[~inside], scatter.pred[~inside], s=10, marker="x", color="tab:red", lw=0.8,
                   label="outside the axes (on the border)")  # fmt: skip
    ax.plot([scatter.lo, scatter.hi], [scatter.lo, scatter.hi], "k--", lw=1, label="prediction = truth")
    ax.set_xlim(scatter.lo, scatter.hi)
    ax.set_ylim(scatter.lo, scatter.hi)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("true c [1/m]")
    ax.set_ylabel("predicted c [1/m]")
    share = 100.0 * n_out / len(scatter.true)
    ax.set_title(
        f"validation: predicted vs true c ({len(scatter.true)} frames)\n"
        f"axes: true c's {ROBUST_PERCENTILES[0]:g}-{ROBUST_PERCENTILES[1]:g} percentile +- {MARGIN:.0%}; "
        f"{n_out} ({share:.1f} %) outside",
        fontsize=9,
    )
    ax.text(
        0.03, 0.97, f"MAE network      {scatter.mae:.5f} 1/m\nMAE mean predictor {scatter.mean_mae:.5f} 1/m",
        transform=ax.transAxes, va="top", ha="left", fontsize=8, family="monospace",
        bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85},
    )  # fmt: skip
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def write_plots(
    imitation: ImitationResult | None, qlearn: QResult | None, pilotnet: PilotNetResult | None, out_dir: Path
) -> list[str]:
    """losses.png and (with validation predictions) c_pred_vs_true.png in out_dir: their names."""
    _agg()
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig = losses_figure(imitation, qlearn, pilotnet)
    fig.savefig(out_dir / "losses.png", dpi=DPI)
    plt.close(fig)
    names = ["losses.png"]
    if imitation is not None:
        mean_mae = imitation.history[-1].mean_mae_c if imitation.history else None
        scatter = curvature_scatter(imitation.val_c_true, imitation.val_c_pred, mean_mae)
        if scatter is not None:
            fig = curvature_figure(scatter)
            fig.savefig(out_dir / "c_pred_vs_true.png", dpi=DPI)
            plt.close(fig)
            names.append("c_pred_vs_true.png")
    return names


__all__ = ["CurvatureScatter", "curvature_figure", "curvature_scatter", "losses_figure", "write_plots"]
