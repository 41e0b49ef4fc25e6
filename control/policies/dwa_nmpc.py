"""DWA-NMPC: the camera obstacle detector, the dynamic window planner and the MPC tracking it.

The detections of each frame go through the tracker (`perception.obstacle_tracker`: confirmed over
frames, constant velocity for moving ones, dropped when unseen) instead of being kept raw; each
track is planned round as a chain of circles `obstacle_depth` deep along the route (the camera sees
a box's near face, not its length). The planner knows the road's width and speed limit from the
route message's map data (`RouteView.width`, `RouteView.speed_limit`; no edges where it gives no
width, the vehicle's top speed where it gives no limit).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from control.dwa import Dwa, DwaSettings, RoadLimits
from control.mpc.settings import MpcSettings
from control.policies.interface import (
    ControlOutput,
    FloatArray,
    Image,
    PerceptionOutput,
    RouteView,
    VehicleState,
    lagged_command,
    stop_output,
)
from control.policies.tracking import MpcTracker
from control.reference import Path
from perception.obstacle_tracker import ObstacleTracker, TrackerSettings
from vehicle.camera import CameraGeometry
from vehicle.model import steer_to_slip
from vehicle.params import VehicleParams

# DWA-NMPC's perception: a camera frame and the pose it was taken at -> obstacle circles [K, 3]
# (x, y, radius) in the map frame (`perception.obstacle_detector` + `to_obstacles`)
CircleDetector = Callable[[Image, tuple[float, float, float]], FloatArray]


class DwaNmpcPolicy:
    """DWA-NMPC: a camera obstacle detector, the DWA local planner on the route, the same MPC."""

    name: ClassVar[str] = "dwa-nmpc"

    def __init__(
        self,
        params: VehicleParams,
        detector: CircleDetector,
        mpc_settings: MpcSettings | None = None,
        dwa_settings: DwaSettings | None = None,
        *,
        tracker_settings: TrackerSettings | None = None,
        obstacle_depth: float | None = None,
        obstacle_margin: float = 0.3,
        obstacle_inward: float = 0.0,
        sight_distance: float | None = 45.0,
        kerb_inset: float | None = 0.25,
    ) -> None:
        self.params = params
        self.detector = detector
        mpc_s = mpc_settings or MpcSettings()
        self.tracker = MpcTracker(params, mpc_s)
        dwa_s = dwa_settings or DwaSettings(horizon_steps=mpc_s.horizon_steps, dt=mpc_s.dt)
        self.dwa = Dwa(params, dwa_s)
        self.obstacles = ObstacleTracker(CameraGeometry.for_vehicle(params), tracker_settings)
        self.obstacle_depth = params.length if obstacle_depth is None else obstacle_depth  # m, assumed box depth
        # m, added to each track's radius: the detector's lateral error and the corners of a box
        # turned to the road, which the circle on its seen face leaves out
        self.obstacle_margin = obstacle_margin
        # m, each track moved this far towards the route and grown by as much: the detector places
        # a box's circle up to ~0.7 m outwards and ~0.2 m narrow (measured on rural-road/1777001);
        # off by default: the wider circles close passable gaps
        self.obstacle_inward = obstacle_inward
        # m from the centre: the detector's circles are within ~0.5 m of a box's inner edge (p90) out
        # to 60 m (rural-road, sinusoid, straight, arc-left-r100 /1777001); the speed lets it stop
        # within 45 m (15.8 m/s for a passenger car); None: no cap
        self.sight_distance = math.inf if sight_distance is None else sight_distance
        # m: a track centred this near the road's edge or beyond is the kerb's pattern (the detector's
        # steady false positives there), not a box on the road; the edge keeps the car off it anyway
        self.kerb_inset = kerb_inset
        self._tracked = np.zeros((0, 5))
        self._tracked_stamp: float | None = None
        self._hint: float | None = None
        self._route: RouteView | None = None  # the route the hint is on
        self._command: tuple[float, float] | None = None  # the last planned (v, omega)

    def reset(self) -> None:
        self.tracker.reset()
        self.obstacles.reset()
        self._tracked = np.zeros((0, 5))
        self._tracked_stamp = None
        self._hint = None
        self._route = None
        self._command = None

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        return None  # the detector looks at every frame

    def decode_scale(self, width: int, height: int) -> int:
        return 1  # the detector's thresholds are tuned on full-size frames

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        t0 = time.perf_counter()
        world = np.asarray(self.detector(image, state.pose), dtype=float).reshape(-1, 3)
        return PerceptionOutput(frame_stamp, 0.0, 0.0, time.perf_counter() - t0, obstacles=world)

    def _obstacles(self, perception: PerceptionOutput, state: VehicleState) -> FloatArray:
        """The tracks [K, 5] at the state's time (each frame folded in once)."""
        if self._tracked_stamp != perception.frame_stamp:
            self._tracked = self.obstacles.update(perception.frame_stamp, state.pose, perception.obstacles)
            self._tracked_stamp = perception.frame_stamp
        out = self._tracked.copy()
        out[:, :2] += out[:, 3:5] * (state.stamp - perception.frame_stamp)
        return out

    def road(self, route: RouteView, state: VehicleState) -> RoadLimits:
        """The road's width and speed limit from the route's map data (no width: no edges; no limit:
        the vehicle's top speed). The limit is the lowest from the car to its braking distance ahead."""
        width = route.width_at if route.width is not None else None
        if route.speed_limit is None:
            return RoadLimits(width, self.params.max_speed)
        s = self._hint if self._hint is not None else float(route.path.project(np.array(state.pose[:2])))
        reach = state.speed**2 / (2.0 * self.params.max_decel) + self.params.length  # m, to a stop, plus a car
        limit = route.lowest_speed_limit(s, s + reach)
        return RoadLimits(width, self.params.max_speed if limit is None else limit)

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        t0 = time.perf_counter()
        state = self.tracker.smoothed(state)
        if route is not self._route:  # a new route: its projection is searched afresh
            self._route, self._hint = route, None
        if perception is None:
            return stop_output(state, perception, t0, "no detections yet")
        road = self.road(route, state)
        tracks = self._obstacles(perception, state)
        if self.kerb_inset is not None and road.width is not None:
            tracks = on_road(tracks, route.path, road.width, self._hint, self.kerb_inset)
        obstacles = deepen(
            tracks,
            route.path,
            self.obstacle_depth,
            self._hint,
            self.obstacle_margin,
            self.obstacle_inward,
        )
        # the dynamic window is centred on the last command (the actuators' setpoints), not on the
        # measured speed: with the powertrain's lag the measured one would cap the acceleration
        if self._command is None:
            speed, slip = state.speed, float(steer_to_slip(state.steer, self.params))
        else:
            speed, slip = lagged_command(self._command[0], state.speed, self.params), self._command[1]
        plan = self.dwa.plan(state.pose, (speed, slip), route.path, obstacles, self._hint, road, self.sight_distance)
        self._hint = float(route.path.project(np.array(state.pose[:2]), self._hint, np.inf))
        w = min(1.0, max(0.0, plan.speed / self.params.max_speed))
        c = math.sin(plan.slip) / self.params.cg_to_rear  # curvature of the chosen constant command
        out = self.tracker.track(state, perception, plan.desired, c, w, None, t0)
        self._command = (plan.speed, plan.slip)
        if plan.blocked:
            return _replace_note(out, "every DWA sample collides: braking")
        return out


def on_road(
    obstacles: FloatArray, path: Path, width: Callable[[FloatArray], FloatArray], hint: float | None, inset: float
) -> FloatArray:
    """The circles [K, 5] whose centre lies more than `inset` (m) inside the road's edges (width(s):
    edge to edge at arc length s of the path, m)."""
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 5)
    out: FloatArray = obs[on_road_mask(obs, path, width, hint, inset)]
    return out


def on_road_mask(
    obstacles: FloatArray, path: Path, width: Callable[[FloatArray], FloatArray], hint: float | None, inset: float
) -> NDArray[np.bool_]:
    """[K] which of the circles [K, >= 2] (`on_road`) are centred more than `inset` inside the edges."""
    obs = np.asarray(obstacles, dtype=float)
    if obs.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    s = np.atleast_1d(path.project(obs[:, :2], hint, np.inf if hint is None else 500.0))
    ref = path.sample(s)
    lateral = -np.sin(ref[:, 2]) * (obs[:, 0] - ref[:, 0]) + np.cos(ref[:, 2]) * (obs[:, 1] - ref[:, 1])
    keep: NDArray[np.bool_] = np.abs(lateral) < 0.5 * np.asarray(width(s), dtype=float) - inset
    return keep


def deepen(
    obstacles: FloatArray, path: Path, depth: float, hint: float | None, margin: float = 0.0, inward: float = 0.0
) -> FloatArray:
    """Each circle [K, 5] grown by `margin`, moved up to `inward` towards the path (not past it) and
    grown by that shift, then continued `depth` metres along the path's direction at it (the box
    behind the face the camera saw): circles of its radius at most one radius apart, the same
    velocity (m)."""
    obs = np.array(obstacles, dtype=float).reshape(-1, 5)
    if obs.shape[0] == 0 or (depth <= 0 and margin == 0 and inward == 0):
        return obs
    s = path.project(obs[:, :2], hint, np.inf if hint is None else 500.0)
    ref = path.sample(np.atleast_1d(s))
    heading = ref[:, 2]
    obs[:, 2] += margin
    if inward > 0:
        normal = np.stack((-np.sin(heading), np.cos(heading)), axis=1)
        lateral = ((obs[:, :2] - ref[:, :2]) * normal).sum(axis=1)
        shift = np.minimum(inward, np.abs(lateral))
        obs[:, :2] -= (np.sign(lateral) * shift)[:, None] * normal
        obs[:, 2] += shift
    if depth <= 0:
        return obs
    rows = [obs]
    for k in range(obs.shape[0]):
        r = max(float(obs[k, 2]), 0.1)
        n = math.ceil(depth / r)
        t = np.arange(1, n + 1) * (depth / n)
        chain = np.repeat(obs[k : k + 1], n, axis=0)
        chain[:, 0] += t * math.cos(heading[k])
        chain[:, 1] += t * math.sin(heading[k])
        rows.append(chain)
    return np.concatenate(rows)


def _replace_note(out: ControlOutput, note: str) -> ControlOutput:
    return ControlOutput(**{**out.__dict__, "note": note})
