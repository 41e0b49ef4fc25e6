"""The paper's candidate-path figure: LVD-NMPC's route-relative candidate trajectories in one frame,
built as the policy builds them (`perception.candidates.build_candidates` from the pose, the start
speed and the allowed speed of the control step, `LvdNmpcPolicy.last_drive`), each coloured by the
network's score for it (the frame's `PerceptionOutput.scores`, score units: the best at 0, a
predicted hit costs >= 1) with a colour bar, the driven one highlighted, over the world's road and
obstacles.

`CandidateCapture` is a fast trial's frame hook (`replay.eval.trial_setup.FrameHook`): it keeps the
first fresh LVD-NMPC frame with the obstacle within range (else the nearest to it) and, at the next
frame, the choice the control steps in between made on that frame's scores.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colors
from matplotlib.cm import ScalarMappable
from matplotlib.figure import Figure
from numpy.typing import NDArray

from control.policies.interface import DrivingPolicy, PerceptionOutput, VehicleState
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.candidates import CandidateSettings, build_candidates
from replay.eval.plots import DPI, draw_world
from replay.eval.trial_setup import route_view
from vehicle.sim.world import World

FloatArray = NDArray[np.float64]
SCORE_FLOOR = -2.0  # score units: the colour scale's lowest (two hits' worth below the best)
CHOSEN_COLOUR = "magenta"
COLOUR_MAP = "viridis"


@dataclass(frozen=True)
class CandidateSnapshot:
    """What the figure draws: one frame's scores and the choice the policy made on them."""

    t: float  # s, the frame's time
    route_xy: FloatArray  # [N, 2] the route the policy drives (world frame)
    pose: tuple[float, float, float]  # the pose the candidates start from (x m, y m, heading rad)
    speed: float  # m/s the candidates start from
    allowed: float  # m/s, level 1 (`perception.candidates.allowed_speed`)
    scores: FloatArray  # [K] the network's, score units
    chosen: int  # the candidate driven
    settings: CandidateSettings
    ahead: float = float("nan")  # m from the pose to the obstacle (along x)


class CandidateCapture:
    """Frame hook: `snapshot`, that of the first fresh frame with the obstacle at `obstacle_x` m
    no more than `within` m ahead, else (`nearest`) that of the frame nearest to it so far (a car
    that never gets there: the figure shows where it stayed). None until one is complete."""

    def __init__(self, world: World, obstacle_x: float, within: float) -> None:
        self.route_xy = np.asarray(route_view(world.road, world.params).xy, dtype=float)
        self.obstacle_x = obstacle_x
        self.within = within
        self.snapshot: CandidateSnapshot | None = None
        self.nearest: CandidateSnapshot | None = None
        self._pending: tuple[float, FloatArray] | None = None  # (t, scores) of the frame being driven

    @property
    def best(self) -> CandidateSnapshot | None:
        return self.snapshot if self.snapshot is not None else self.nearest

    def __call__(self, policy: DrivingPolicy, t: float, state: VehicleState, out: PerceptionOutput) -> None:
        if self.snapshot is not None or not isinstance(policy, LvdNmpcPolicy) or policy.candidates is None:
            return
        pending, self._pending = self._pending, None
        drive = policy.last_drive
        if pending is not None and drive is not None:  # the steps since the pending frame drove on its scores
            snap = CandidateSnapshot(
                pending[0], self.route_xy, (drive.x, drive.y, drive.heading), drive.speed, drive.allowed,
                pending[1], drive.index, policy.candidates, self.obstacle_x - drive.x,
            )  # fmt: skip
            if snap.ahead <= self.within:
                self.snapshot = snap
                return
            if self.nearest is None or abs(snap.ahead) < abs(self.nearest.ahead):
                self.nearest = snap
        if out.fresh and out.scores is not None:
            self._pending = (t, np.asarray(out.scores, dtype=float).copy())


def candidates_figure(world: World, snap: CandidateSnapshot) -> Figure:
    """Every candidate from the snapshot's pose coloured by its score (colour bar), the driven one
    thick in magenta, their end points marked, over the road and obstacles at the frame's time."""
    import matplotlib.pyplot as plt

    cands = build_candidates(snap.route_xy, snap.pose, snap.speed, snap.allowed, world.params, snap.settings)
    fig, ax = plt.subplots(figsize=(8, 6.5))
    draw_world(ax, world, snap.t)
    q = np.asarray(snap.scores, dtype=float)
    lo = min(max(float(np.min(q)), SCORE_FLOOR), float(np.max(q)) - 1e-3)
    norm = colors.Normalize(vmin=lo, vmax=float(np.max(q)))
    cmap = plt.get_cmap(COLOUR_MAP)
    for k in np.argsort(q):  # the best drawn last, on top
        xy = cands.path[k, :, :2]
        ax.plot(xy[:, 0], xy[:, 1], color=cmap(norm(q[k])), lw=0.9, alpha=0.85)
        ax.plot(xy[-1, 0], xy[-1, 1], "o", color=cmap(norm(q[k])), ms=3)
    k = snap.chosen
    xy = cands.path[k, :, :2]
    label = f"driven: offset {cands.offset[k]:+.2f} m, speed level {cands.level[k]:.2f}, score {q[k]:.2f}"
    ax.plot(xy[:, 0], xy[:, 1], color=CHOSEN_COLOUR, lw=2.6, zorder=5, label=label)
    # its end as well: a stop from standstill is a line of no length
    ax.plot(xy[-1, 0], xy[-1, 1], "*", color=CHOSEN_COLOUR, ms=14, mec="k", mew=0.6, zorder=7,
            label="end of the driven one")  # fmt: skip
    best = int(np.argmax(q))
    if best != k:
        xy_b = cands.path[best, :, :2]
        label = f"best scored (not driven: hysteresis or a stop): offset {cands.offset[best]:+.2f} m"
        ax.plot(xy_b[:, 0], xy_b[:, 1], color="k", lw=1.2, ls="--", zorder=5, label=label)
    ax.plot(*snap.pose[:2], marker="o", color="k", ms=6, zorder=6, label="vehicle")
    extend = "min" if float(np.min(q)) < lo else "neither"
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.8, extend=extend)
    bar.set_label("network score (score units; best 0, a hit costs >= 1)")
    pts = cands.path[..., :2].reshape(-1, 2)
    x0, x1 = min(snap.pose[0], float(pts[:, 0].min())), max(snap.pose[0], float(pts[:, 0].max()))
    y0, y1 = float(pts[:, 1].min()), float(pts[:, 1].max())
    pad = 0.1 * max(x1 - x0, y1 - y0, 4.0 * world.params.length)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"LVD-NMPC's {len(cands)} route-relative candidates ({len(snap.settings.offsets)} offsets x "
        f"{len(snap.settings.levels)} speed levels)\nt = {snap.t:.2f} s, obstacle {snap.ahead:.1f} m ahead, "
        f"from {snap.speed:.2f} m/s, level 1 = {snap.allowed:.2f} m/s\ndots: the ends, "
        f"{snap.settings.horizon:g} s ahead",
        fontsize=9,
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=7)
    return fig


def plot_candidates(world: World, snap: CandidateSnapshot, path: Path) -> Path:
    """`candidates_figure` saved as a PNG at `path`."""
    import matplotlib.pyplot as plt

    fig = candidates_figure(world, snap)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


__all__ = ["CandidateCapture", "CandidateSnapshot", "candidates_figure", "plot_candidates"]
