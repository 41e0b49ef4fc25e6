"""The evaluation's figures (matplotlib, Agg backend: files only, no display).

- `plot_route`: the methods' driven paths and the expert's over one route's world, with the road
  edges and the obstacles (static boxes; the other vehicles' boxes at a few times along their way).
- `model_car_world` + `plot_model_car_drive`: the paper's figure of velocity, steering, position
  error and heading error over a 10 m model-car drive with an obstacle on the route at 5 m
  (errors against the reference route, the road's centre line; actuator limits in black).
(The candidate-path figure: `replay.eval.candidate_figure`.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from numpy.typing import NDArray

from perception.geometry import wrap_angle
from vehicle.params import MODEL_CAR, VehicleParams
from vehicle.sim.routes import MODEL, Road, RouteDef, build_road, constant
from vehicle.sim.trial_record import Trajectory, TrialRecord
from vehicle.sim.world import EVAL_SEED_START, Box, StaticObstacle, World

FloatArray = NDArray[np.float64]
COLOURS = {"lvd-nmpc": "tab:green", "dwa-nmpc": "tab:blue", "pilotnet": "tab:orange", "expert": "black"}
DPI = 110


def _colour(name: str) -> str:
    return COLOURS.get(name, "tab:purple")


def draw_world(ax: Axes, world: World, t_end: float = 0.0) -> None:
    """Road edges, static obstacles (red: blocking) and the other vehicles at t = 0 .. t_end."""
    rd = world.road
    for edge in (rd.left_edge, rd.right_edge):
        ax.plot(edge[:, 0], edge[:, 1], color="0.55", lw=0.8)
    ax.plot(rd.x, rd.y, color="0.8", lw=0.6, ls="--")
    for ob in world.static:
        ax.add_patch(Polygon(ob.box.corners(), closed=True, color="tab:red" if ob.blocking else "0.3", alpha=0.8))
    for t in np.linspace(0.0, max(t_end, 0.0), 4) if world.dynamic else ():
        for other in world.dynamic:
            if other.active(rd, float(t)):
                box = other.box_on(rd, float(t))
                ax.add_patch(Polygon(box.corners(), closed=True, fill=False, ec="tab:purple", lw=0.8))


def plot_route(
    world: World, records: Sequence[TrialRecord], reference: Trajectory | None, path: Path, title: str = ""
) -> Path:
    """One world: each record's driven path (its outcome in the legend) and the expert's."""
    fig, ax = plt.subplots(figsize=(8, 6))
    t_end = max((float(r.t[-1]) for r in records if len(r.t)), default=0.0)
    draw_world(ax, world, t_end)
    if reference is not None and len(reference):
        ax.plot(reference.x, reference.y, color=_colour("expert"), lw=1.2, ls=":", label="expert (ground truth)")
    for rec in records:
        ax.plot(rec.x, rec.y, color=_colour(rec.method), lw=1.4, label=f"{rec.method}: {rec.outcome.name.lower()}")
        if len(rec.x):
            ax.plot(rec.x[-1], rec.y[-1], marker="x" if rec.outcome.name in ("COLLISION", "OFF_ROAD") else "o",
                    color=_colour(rec.method), ms=7)  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{world.road.name}, seed {world.seed}")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


# --- the 10 m model-car drive ------------------------------------------------------------------

MODEL_DRIVE_LENGTH = 10.0  # m, the paper's trial distance
MODEL_OBSTACLE_S = 5.0  # m, the obstacle's position along the route


def model_car_world(params: VehicleParams = MODEL_CAR, obstacle_width: float = 0.2, road_width: float = 1.4) -> World:
    """A straight 10 m model-car road with one static box on the centre line at 5 m, passable on
    either side: 1.4 m wide (the indoor routes' 1 m leaves the expert no room for its margins
    around a 0.2 m box: it would stop), so 0.6 m gaps for the 0.28 m wide car."""
    defn = RouteDef(
        "model-straight-10m", MODEL_DRIVE_LENGTH, constant(0.0), constant(road_width), MODEL, params.max_speed, 0.02,
        lanes=1, description="the paper's 10 m model-car trial: a straight with an obstacle on the route at 5 m",
    )  # fmt: skip
    rd = build_road(defn)
    box = Box(MODEL_OBSTACLE_S, 0.0, 0.0, obstacle_width, obstacle_width, 0.25)
    return World(rd, params, EVAL_SEED_START, static=[StaticObstacle(box, MODEL_OBSTACLE_S, 0.0, blocking=False)])


def route_errors(road: Road, x: FloatArray, y: FloatArray, heading: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(signed lateral offset from the centre line, m; heading error against it, rad)."""
    proj = road.project(x, y)
    return np.asarray(proj.lateral, dtype=float), wrap_angle(heading - proj.heading)


def plot_model_car_drive(
    world: World, records: Sequence[TrialRecord], reference: Trajectory | None, path: Path
) -> Path:
    """Velocity, steering, position error and heading error against the distance travelled."""
    p = world.params
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    series: list[tuple[str, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray | None]] = []
    for rec in records:
        series.append((rec.method, rec.x, rec.y, rec.heading, rec.speed, rec.steer))
    if reference is not None and len(reference):
        series.append(("expert", reference.x, reference.y, reference.heading, reference.speed, None))
    for name, x, y, heading, speed, steer in series:
        lat, dh = route_errors(world.road, x, y, heading)
        dist = x - world.road.x[0]  # along the straight
        kw = {"color": _colour(name), "lw": 1.3, "label": name, "ls": ":" if name == "expert" else "-"}
        axes[0].plot(dist, speed, **kw)
        if steer is not None:
            axes[1].plot(dist, np.degrees(steer), **kw)
        axes[2].plot(dist, lat, **kw)
        axes[3].plot(dist, np.degrees(dh), **kw)
    axes[0].axhline(p.max_speed, color="k", lw=1.0)
    for sign in (1, -1):
        axes[1].axhline(sign * math.degrees(p.max_steer), color="k", lw=1.0)
    for ax in axes:
        ax.axvline(MODEL_OBSTACLE_S, color="tab:red", lw=0.8, ls="--")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("velocity [m/s]")
    axes[1].set_ylabel("steering [deg]")
    axes[2].set_ylabel("position error [m]")
    axes[3].set_ylabel("heading error [deg]")
    axes[3].set_xlabel("distance travelled [m] (obstacle at 5 m, red)")
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title("10 m model-car drive, obstacle on the route at 5 m (actuator limits in black)")
    return _save(fig, path)


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_summary_bars(summaries: Mapping[str, Mapping[str, float]], path: Path) -> Path:
    """Crash %, goal %, average speed and step time per method, side by side."""
    keys = (("crash_pct", "crash [%]"), ("goal_pct", "goal reach [%]"), ("avg_speed", "avg. speed [m/s]"),
            ("step_ms_p50", "step time p50 [ms]"))  # fmt: skip
    fig, axes = plt.subplots(1, len(keys), figsize=(12, 3))
    names = list(summaries)
    for ax, (key, label) in zip(axes, keys, strict=True):
        vals = [float(summaries[n].get(key, math.nan)) for n in names]
        ax.bar(names, [0.0 if math.isnan(v) else v for v in vals], color=[_colour(n) for n in names])
        ax.set_title(label, fontsize=9)
        ax.tick_params(axis="x", labelsize=7, rotation=20)
    return _save(fig, path)
