"""The camera-limited expert: the privileged expert (`vehicle.sim.expert.Expert`) given only what
the vehicle's camera can show it.

It knows the map (the route is given to every method) but an obstacle only once it has been inside
the camera's view: in front of the camera, inside the image (the geometry of `vehicle.camera`, the
one `vehicle.sim.render.make_camera` renders with) and within `sight_range` of it, at a camera
frame (20 Hz). Static obstacles, once seen, are remembered (they do not move); another vehicle is
followed with its true motion while in view and extrapolated at its last seen speed when out of it.
Occlusion is not modelled: a wall behind a car counts as seen (our detector sees past the car's
roof too, and the car stops before the wall anyway).

Sight range: 60 m on the passenger car (scaled with the vehicle's length for the model car), the
camera obstacle detector's reliable range (every 10-15 m range bin up to 60 m at recall >= 0.8:
`perception/train/detector_eval.py`, docs/benchmarks.md, docs/eval/report.md).

Speed: the privileged expert's laws (curves, sidesteps, stops, car following), and never faster
than lets it stop, at `decel_fraction` (0.8) of the car's deceleration and after the speed loop's
lag, within the distance it can see along the road: the sight range, shortened where the planned
path leaves the horizontal field of view on curves. The remaining fifth of the deceleration is the
reserve for an obstacle that comes into view at the edge of sight. Without this cap a wall that
comes into view at 60 m at 25 m/s is hit (the stop needs ~62 m at 5 m/s^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vehicle.camera import CameraGeometry, sight_range
from vehicle.sim.expert import Expert, Other
from vehicle.sim.world import Box

FloatArray = NDArray[np.float64]

DECEL_FRACTION = 0.8  # of max_decel: the deceleration the sight cap plans with
CAMERA_HZ = 20.0  # Hz: the camera's frame rate (the daemon's `rates.camera_hz`)


@dataclass(frozen=True)
class Sighting:
    """Another vehicle at the last frame it was in view."""

    t: float  # s
    s: float  # arc length of its centre, m
    speed: float  # m/s
    length: float  # m
    stops: bool


@dataclass
class LimitedExpert(Expert):
    """The expert that plans only around the obstacles its camera has shown it (module docstring)."""

    sight_range: float = 0.0  # m; 0 -> SIGHT_RANGE scaled by the vehicle's length
    decel_fraction: float = DECEL_FRACTION
    camera_hz: float = CAMERA_HZ
    cap_speed: bool = True  # False: no visible-distance speed cap (to show what it prevents)
    camera: CameraGeometry | None = None  # None -> the vehicle's windscreen camera
    known_static: set[int] = field(default_factory=set)  # indices into world.static it has seen
    sightings: dict[int, Sighting] = field(default_factory=dict)  # index into world.dynamic -> last seen
    sight: float = 0.0  # m, the distance it could see along its path at the last command

    def __post_init__(self) -> None:
        p = self.world.params
        if self.sight_range <= 0.0:
            self.sight_range = sight_range(p)
        if not 0.0 < self.decel_fraction <= 1.0:
            raise ValueError("decel_fraction must lie in (0, 1]")
        if self.camera is None:
            self.camera = CameraGeometry.for_vehicle(p)
        self.near = 0.25 * self.camera.mount.height  # m: the renderer's near plane (`Camera.near`)
        self.a_sight = self.decel_fraction * p.max_decel
        self._next_frame = 0.0  # s, time of the next camera frame
        self._seen_now: set[int] = set()  # dynamic obstacles in view at the last frame
        super().__post_init__()  # plans around world.static; replaced by the empty plan below
        self.plan_around([])

    # -- what the camera shows ---------------------------------------------------------------
    def in_view(self, box: Box, pose: tuple[float, float, float]) -> bool:
        """Whether any point of the box (footprint corners and edge midpoints, at the ground and at
        its top) is in front of the camera, inside the image and within sight range."""
        cam = self.camera
        assert cam is not None
        c = box.corners()
        ring = np.concatenate((c, 0.5 * (c + np.roll(c, -1, axis=0))), axis=0)  # [8, 2]
        pts = np.concatenate((np.c_[ring, np.zeros(8)], np.c_[ring, np.full(8, box.height)]), axis=0)
        veh = cam.world_to_vehicle(pts, pose)
        rng = np.hypot(veh[:, 0] - cam.mount.forward, veh[:, 1])
        uv, depth = cam.project(veh)
        k = cam.intrinsics
        inside = (
            (depth > self.near)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < k.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < k.height)
            & (rng <= self.sight_range)
        )
        return bool(np.any(inside))

    def observe(self, pose: tuple[float, float, float], t: float) -> None:
        """One camera frame at `pose`, time t: remember the static obstacles it shows, update the
        vehicles in view."""
        w = self.world
        new = {i for i, ob in enumerate(w.static) if i not in self.known_static and self.in_view(ob.box, pose)}
        if new:
            self.known_static |= new
            self.plan_around([w.static[i] for i in sorted(self.known_static)])
        self._seen_now = set()
        for i, other in enumerate(w.dynamic):
            if other.active(w.road, t) and self.in_view(other.box_on(w.road, t), pose):
                self._seen_now.add(i)
                self.sightings[i] = Sighting(
                    t, other.s_at(t), other.speed_at(t), other.length, other.stop_s is not None
                )

    def others(self, t: float) -> list[Other]:
        """The vehicles it has seen: true motion while in view, constant speed since the last sighting."""
        w = self.world
        out = []
        for i, seen in self.sightings.items():
            if i in self._seen_now:
                other = w.dynamic[i]
                if other.active(w.road, t):
                    out.append(Other(other.s_at(t), other.speed_at(t), other.length, seen.stops))
                continue
            s = seen.s + seen.speed * max(0.0, t - seen.t)
            if s <= w.road.length:
                out.append(Other(s, seen.speed, seen.length, seen.stops))
        return out

    # -- how far it can see --------------------------------------------------------------------
    def sight_distance(self, pose: tuple[float, float, float], s: float) -> float:
        """m of its planned path ahead of the front bumper that lie inside the horizontal field of
        view and within sight range (the road beyond a bend's edge of the image is unseen); the
        road's end counts as seen (the goal is on the map)."""
        cam = self.camera
        assert cam is not None
        p = self.world.params
        road = self.world.road
        front = s + 0.5 * p.length
        if front >= road.length:
            return math.inf
        step = max(road.ds, 0.05 * p.length)
        ahead = front + np.arange(0.0, self.sight_range + step, step)
        beyond = ahead > road.length
        ahead = np.minimum(ahead, road.length)
        path = np.asarray(road.pose_at(ahead, self.lateral_plan(ahead)), dtype=float)
        seen = cam.visible_distance(path[..., :2], front + np.arange(len(ahead)) * step, pose, self.sight_range, beyond)
        return math.inf if seen >= (len(ahead) - 1) * step and bool(beyond[-1]) else seen

    # -- driving -------------------------------------------------------------------------------
    def speed_limit(self, s: float, speed: float, t: float) -> float:
        v = super().speed_limit(s, speed, t)
        if not self.cap_speed:
            return v
        p = self.world.params
        gap = self.sight - self.config.standoff * p.length - speed * p.speed_time_constant
        return min(v, math.sqrt(2.0 * self.a_sight * max(0.0, gap)))

    def act(self, pose: tuple[float, float, float], speed: float, t: float, s: float) -> tuple[float, float]:
        """As `Expert.act`, looking through the camera first when a frame is due."""
        if t + 1e-9 >= self._next_frame:
            self.observe(pose, t)
            self._next_frame = t + 1.0 / self.camera_hz
        self.sight = self.sight_distance(pose, s)
        return super().act(pose, speed, t, s)
