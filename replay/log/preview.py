"""A still of the shipped Foxglove layout (docs/foxglove/lvd-nmpc.json) drawn from a real log with
matplotlib, for the README where no Foxglove app runs:

    python -m replay.log.preview examples/demo-lvd-nmpc -o docs/foxglove/preview.png   # make preview

Read with the project's MCAP reader (`replay.log.reader`), the panels are drawn from the log's own
Foxglove channels, as Foxglove would draw them:
- the 3-D scene from above at one moment (`at`, default the last candidate scene): `/scene/map`
  (route, road edges), `/scene/obstacles/true` (grey) and `/scene/obstacles/detected` (red),
  `/scene/candidates` (faint, by score; the driven one magenta), `/scene/plan` (desired green,
  predicted blue, the footprint placed by `/tf`);
- the camera frame (`/camera/front`) nearest that moment with the desired and predicted paths
  projected through `/tf` (map -> base_link), `/tf_static` (base_link -> camera_front) and the
  logged `/camera/front/calibration` (K), the way Foxglove's Image panel overlays them;
- speed (odometry, target), steering (measured, commanded) and the network's c and w over time
  (`/lvd/odometry`, `/lvd/plan`).
"""

from __future__ import annotations

import argparse
import bisect
import io
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display: files only

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle
from PIL import Image
from scipy.spatial.transform import Rotation

from bridge.record import log_format as fmt
from replay.log.reader import read_log

TOPICS = (
    fmt.SCENE_MAP_TOPIC, fmt.SCENE_PLAN_TOPIC, fmt.SCENE_CANDIDATES_TOPIC, fmt.SCENE_TRUTH_TOPIC,
    fmt.SCENE_DETECTED_TOPIC, fmt.TF_TOPIC, fmt.TF_STATIC_TOPIC, fmt.IMAGE_TOPIC, fmt.CALIBRATION_TOPIC,
    "/lvd/odometry", "/lvd/plan",
)  # fmt: skip
VIEW_AHEAD_M = 60.0  # m of the scene shown ahead of the car, and half of it behind and to each side


@dataclass(frozen=True)
class PreviewReport:
    output: Path
    at_s: float  # s since the log's first record: the moment of the scene and the camera
    candidates: int  # candidate trajectories drawn
    image_size: tuple[int, int]  # the camera frame's width, height


class _Log:
    """The records the preview needs, by topic, in log-time order: (log time s, value)."""

    def __init__(self, path: Path) -> None:
        self.by_topic: dict[str, list[tuple[float, Any]]] = {t: [] for t in TOPICS}
        for record in read_log(path, TOPICS):
            self.by_topic[record.topic].append((record.log_time_ns / 1e9, record.value))
        times = [t for values in self.by_topic.values() for t, _ in values[:1]]
        if not times:
            raise ValueError(f"{path}: nothing the preview draws")
        self.t0 = min(times)

    def at(self, topic: str, t: float) -> Any | None:
        """The last record of `topic` at or before `t` (the first one if all are later; None: none)."""
        values = self.by_topic[topic]
        if not values:
            return None
        i = bisect.bisect_right([v[0] for v in values], t) - 1
        return values[max(0, i)][1]

    def nearest(self, topic: str, t: float) -> Any | None:
        values = self.by_topic[topic]
        return min(values, key=lambda v: abs(v[0] - t))[1] if values else None


def _rgba(colour: Any) -> tuple[float, float, float, float]:
    return (colour.r, colour.g, colour.b, colour.a)


def _xy(line: Any) -> np.ndarray[Any, Any]:
    return np.array([(p.x, p.y) for p in line.points], dtype=float).reshape(-1, 2)


def _transform(tf: Any) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """(R, t) of a foxglove.FrameTransform: a point in the child frame is R p + t in the parent."""
    r = tf.rotation
    return Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix(), np.array(
        [tf.translation.x, tf.translation.y, tf.translation.z]
    )


def _draw_lines(ax: Any, update: Any | None, width: float = 1.5, zorder: int = 2) -> int:
    if update is None:
        return 0
    n = 0
    for entity in update.entities:
        for line in entity.lines:
            xy = _xy(line)
            if len(xy):
                lw = width * (2.0 if entity.id.endswith("chosen") else 0.6 if entity.id == "plan/candidates" else 1.0)
                ax.plot(xy[:, 0], xy[:, 1], color=_rgba(line.color), lw=lw, zorder=zorder)
                n += 1
    return n


def _draw_boxes(ax: Any, update: Any | None, edge: str) -> None:
    for entity in [] if update is None else update.entities:
        for cube in entity.cubes:
            q = cube.pose.orientation
            heading = 2.0 * np.arctan2(q.z, q.w)
            _rectangle(ax, cube.pose.position.x, cube.pose.position.y, heading, cube.size.x, cube.size.y, edge)
        for cyl in entity.cylinders:
            circle = Circle((cyl.pose.position.x, cyl.pose.position.y), cyl.size.x / 2, fc="none", ec=edge, lw=2)
            ax.add_patch(circle)


def _rectangle(ax: Any, x: float, y: float, heading: float, length: float, width: float, colour: str) -> None:
    c, s = np.cos(heading), np.sin(heading)
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
    xy = corners @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.fill(xy[:, 0], xy[:, 1], fc=colour, ec=colour, alpha=0.5, zorder=3)


def _scene(ax: Any, log: _Log, t: float) -> int:
    ax.set_facecolor("#15171c")
    _draw_lines(ax, log.at(fmt.SCENE_MAP_TOPIC, t), 1.2, 1)
    _draw_boxes(ax, log.at(fmt.SCENE_TRUTH_TOPIC, t), "#9a9a9a")
    _draw_boxes(ax, log.at(fmt.SCENE_DETECTED_TOPIC, t), "#ff3319")
    drawn = _draw_lines(ax, log.at(fmt.SCENE_CANDIDATES_TOPIC, t), 1.5, 2)
    candidates = max(0, drawn - 1)
    _draw_lines(ax, log.at(fmt.SCENE_PLAN_TOPIC, t), 2.0, 4)
    tf = log.at(fmt.TF_TOPIC, t)
    if tf is not None:
        rot, pos = _transform(tf)
        heading = float(np.arctan2(rot[1, 0], rot[0, 0]))
        plan = log.at(fmt.SCENE_PLAN_TOPIC, t)
        cubes = [c for e in ([] if plan is None else plan.entities) if e.id == "vehicle/footprint" for c in e.cubes]
        if cubes:
            _rectangle(ax, pos[0], pos[1], heading, cubes[0].size.x, cubes[0].size.y, "#e6e6f2")
        ahead = np.array([np.cos(heading), np.sin(heading)])
        centre = pos[:2] + ahead * VIEW_AHEAD_M / 4
        half = VIEW_AHEAD_M * 3 / 4
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half * 0.6, centre[1] + half * 0.6)
    ax.set_aspect("equal", adjustable="box")
    ax.set_title("3-D scene from above (map)", fontsize=10)
    ax.tick_params(labelsize=7)
    return candidates


def _camera(ax: Any, log: _Log, t: float) -> tuple[int, int]:
    frame, calib = log.nearest(fmt.IMAGE_TOPIC, t), log.nearest(fmt.CALIBRATION_TOPIC, t)
    if frame is None:
        ax.set_axis_off()
        return (0, 0)
    image = np.asarray(Image.open(io.BytesIO(frame.data)).convert("RGB"))
    ax.imshow(image)
    tf, mount, plan = log.at(fmt.TF_TOPIC, t), log.at(fmt.TF_STATIC_TOPIC, t), log.at(fmt.SCENE_PLAN_TOPIC, t)
    if calib is not None and tf is not None and mount is not None and plan is not None:
        k = np.array(calib.K).reshape(3, 3)
        r_map, t_map = _transform(tf)  # base_link in map
        r_cam, t_cam = _transform(mount)  # camera_front in base_link
        for entity in plan.entities:
            if entity.frame_id != fmt.MAP_FRAME:
                continue
            for line in entity.lines:
                xy = _xy(line)
                points = np.column_stack((xy, np.zeros(len(xy))))
                base = (points - t_map) @ r_map  # map -> base_link: R^T (p - t)
                cam = (base - t_cam) @ r_cam
                cam = cam[cam[:, 2] > 0.5]  # in front of the lens
                if len(cam):
                    uv = cam @ k.T
                    ax.plot(uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], color=_rgba(line.color), lw=2.5)
    ax.set_xlim(0, image.shape[1])
    ax.set_ylim(image.shape[0], 0)
    ax.set_axis_off()
    ax.set_title("front camera with the plan (calibration + transforms)", fontsize=10)
    return (int(image.shape[1]), int(image.shape[0]))


def _plots(axes: Sequence[Any], log: _Log, t: float) -> None:
    odometry, plans = log.by_topic["/lvd/odometry"], log.by_topic["/lvd/plan"]
    to = np.array([v[0] for v in odometry]) - log.t0
    tp = np.array([v[0] for v in plans]) - log.t0
    speed, steer, cw = axes
    speed.plot(to, [v[1].speed for v in odometry], label="odometry")
    speed.plot(tp, [v[1].speed_cmd for v in plans], label="plan: target")
    speed.set_ylabel("m/s", fontsize=8)
    speed.set_title("speed", fontsize=9)
    steer.plot(tp, [v[1].state.steer if v[1].state is not None else np.nan for v in plans], label="measured")
    steer.plot(tp, [v[1].steer_cmd for v in plans], label="commanded")
    steer.set_ylabel("rad", fontsize=8)
    steer.set_title("steering (front wheels)", fontsize=9)
    cw.plot(tp, [v[1].curvature for v in plans], label="c (1/m)")
    cw.plot(tp, [v[1].width for v in plans], label="w")
    cw.set_title("vision: c and w", fontsize=9)
    cw.set_xlabel("log time (s)", fontsize=8)
    for ax in axes:
        ax.axvline(t - log.t0, color="#888", lw=0.8, ls="--")
        ax.legend(fontsize=7, loc="upper left")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)


def render_preview(
    log_path: str | os.PathLike[str], output: str | os.PathLike[str], *, at: float | None = None, dpi: int = 80
) -> PreviewReport:
    """Draw the preview of a log file or run directory into `output` (PNG). `at`: s since the log's
    first record (default: the last candidate scene, else the last plan scene)."""
    log = _Log(Path(log_path))
    if at is None:
        moments = log.by_topic[fmt.SCENE_CANDIDATES_TOPIC] or log.by_topic[fmt.SCENE_PLAN_TOPIC]
        t = moments[-1][0] if moments else log.t0
    else:
        t = log.t0 + at
    fig = plt.figure(figsize=(16, 9))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.15), hspace=0.45, wspace=0.12)
    candidates = _scene(fig.add_subplot(grid[:2, 0]), log, t)
    size = _camera(fig.add_subplot(grid[0:2, 1]), log, t)
    plots = grid[2, :].subgridspec(1, 3, wspace=0.25)
    _plots([fig.add_subplot(plots[0, i]) for i in range(3)], log, t)
    fig.suptitle(f"{Path(log_path).name}: the Foxglove layout (docs/foxglove/lvd-nmpc.json), drawn by matplotlib")
    out = Path(output)
    fig.savefig(out, dpi=dpi, pil_kwargs={"optimize": True})
    plt.close(fig)
    return PreviewReport(out, t - log.t0, candidates, size)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m replay.log.preview", description=__doc__.splitlines()[0])
    parser.add_argument("log", help="a part-NNNN.mcap file or a run directory")
    parser.add_argument("-o", "--out", required=True, help="the PNG to write")
    parser.add_argument("--at", type=float, default=None, help="s since the log's start (default: its last scene)")
    args = parser.parse_args(argv)
    try:
        report = render_preview(args.log, args.out, at=args.at)
    except (OSError, ValueError, fmt.LogFormatError) as exc:
        print(f"preview: error: {exc}", file=sys.stderr)
        return 2
    print(f"{report.output}  at {report.at_s:.2f} s, {report.candidates} candidates, camera {report.image_size}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
