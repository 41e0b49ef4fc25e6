"""The three driving policies of the paper behind one interface: LVD-NMPC, DWA-NMPC, PilotNet.

A policy has two stages, which the daemon, the simulator evaluation and the offline re-run all
drive the same way:
- `perceive(image, frame_stamp, state, route)` once per camera frame (the network; run off the
  event loop). It may keep state across frames (the augmented memory), so frames must be given
  in order.
- `control(state, route, perception)` at the control rate (50 Hz) with the newest perception
  output; it returns the command (front-wheel angle and target speed) and the plan.
Both are deterministic given the same inputs in the same order, which is what makes a logged
drive re-runnable (`lvd replay rerun`). Nothing here knows of Zenoh, CAN, MCAP or asyncio.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.mpc.result import MpcStats
from control.reference import Path
from perception.frames import check_frame_size, decode_jpeg
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

POLICY_NAMES = ("lvd-nmpc", "dwa-nmpc", "pilotnet")


@dataclass(frozen=True)
class VehicleState:
    """The vehicle as the controller knows it (odometry plus the last measured steering)."""

    stamp: float  # s, source time of the odometry
    x: float  # m, map frame
    y: float  # m, map frame
    heading: float  # rad
    speed: float  # m/s
    yaw_rate: float = 0.0  # rad/s
    steer: float = 0.0  # front-wheel angle, rad (measured by the steering ECU, or last commanded)

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.heading)

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.x, self.y, self.heading, self.speed, self.yaw_rate, self.steer))


@dataclass(frozen=True)
class RouteView:
    """The global reference route z_ref as a polyline (map frame), with the map data the route
    message carried: the road's width and speed limit at each of the path's points (`path.s`),
    linear in between; None where the route gave none."""

    route_id: str
    path: Path
    width: FloatArray | None = field(default=None, compare=False)  # m, edge to edge, [len(path.s)]
    speed_limit: FloatArray | None = field(default=None, compare=False)  # m/s, [len(path.s)]

    @classmethod
    def from_points(
        cls,
        route_id: str,
        points: NDArray[np.float64],
        width: ArrayLike | None = None,
        speed_limit: ArrayLike | None = None,
    ) -> RouteView:
        """The route through `points` [N, 2]; `width` and `speed_limit`, if given, one per point
        (ValueError for a wrong length or a value that is not finite and positive)."""
        path = Path(points)
        # arc length of every given point (repeated points, which the path drops, add nothing)
        seg = np.diff(np.asarray(points, dtype=float), axis=0)
        s = np.concatenate(([0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))))
        return cls(route_id, path, _on_path(path, s, width, "width"), _on_path(path, s, speed_limit, "speed_limit"))

    @property
    def xy(self) -> FloatArray:
        return self.path.points

    def width_at(self, s: ArrayLike) -> FloatArray:
        """The road's width (m) at arc lengths s of the path (clamped to it); only where known."""
        if self.width is None:
            raise ValueError(f"route {self.route_id!r} carries no road width")
        out: FloatArray = np.interp(np.asarray(s, dtype=float), self.path.s, self.width)
        return out

    def lowest_speed_limit(self, s0: float, s1: float) -> float | None:
        """The lowest speed limit (m/s) on [s0, s1] of the path; None where the route gives none."""
        if self.speed_limit is None:
            return None
        lo, hi = min(s0, s1), max(s0, s1)
        inside = self.speed_limit[(self.path.s > lo) & (self.path.s < hi)]
        ends = np.interp([lo, hi], self.path.s, self.speed_limit)
        return float(min(ends.min(), inside.min(initial=np.inf)))


def _on_path(path: Path, s: FloatArray, values: ArrayLike | None, name: str) -> FloatArray | None:
    """Per-point values given over the arc lengths `s` of the points, at the path's points."""
    if values is None:
        return None
    v = np.asarray(values, dtype=float)
    if v.shape != s.shape:
        raise ValueError(f"route {name}: {v.size} values for {s.size} points")
    if not np.all(np.isfinite(v) & (v > 0.0)):
        raise ValueError(f"route {name}: every value must be finite and positive")
    on_path: FloatArray = np.interp(path.s, s, v)
    return on_path


@dataclass(frozen=True)
class Sighting:
    """The camera obstacle detector's circles in one frame, with where and when they were seen."""

    stamp: float  # s, source time of the frame the circles were found in
    pose: tuple[float, float, float]  # the vehicle's (x m, y m, heading rad) then, map frame
    circles: FloatArray  # [K, 3] x, y, radius (m), map frame


@dataclass(frozen=True)
class PerceptionOutput:
    """What a policy's perception stage saw in one camera frame."""

    frame_stamp: float  # s, source time of the frame
    c: float  # road curvature estimate, 1/m (LVD; for the others the curvature their output implies)
    w: float  # traversable width / speed fraction in [0, 1]
    compute_s: float  # s, time of the perception stage
    steer: float | None = None  # PilotNet: the network's steering angle, rad
    obstacles: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))  # DWA-NMPC: [K, 3] circles, map frame
    fresh: bool = True  # False: the network skipped this frame (see LvdNmpcPolicy.frame_period); values repeated
    # LVD-NMPC: [K] the learned scores of the route-relative candidates (perception.candidates); None: none
    scores: FloatArray | None = field(default=None, compare=False)
    # LVD-NMPC: [O] m per candidate offset, how far the car can go on it before an obstacle (the
    # free-distance head; inf: nothing seen in the way); None: weights without the head
    free: FloatArray | None = field(default=None, compare=False)
    # LVD-NMPC's detector check: the detector's last finished frame, a frame behind this one (it runs
    # on its own thread beside the network); None: no check, or no frame finished yet
    sighting: Sighting | None = field(default=None, compare=False)


@dataclass(frozen=True)
class CandidateDrive:
    """LVD-NMPC's choice among its route-relative candidates at one control step: what the log
    needs to draw all of them as the policy would build them (`perception.candidates`), off the
    control path (the log writer's thread builds them; the step only hands over these numbers)."""

    index: int  # the candidate driven (offset-major, `perception.candidates.candidate_grid`)
    x: float  # m, map frame: the pose the candidates start from (the smoothed state)
    y: float
    heading: float  # rad
    speed: float  # m/s the candidates start from (the speed last commanded, lagged)
    allowed: float  # m/s, the candidates' level 1 (`perception.candidates.allowed_speed`)


@dataclass(frozen=True)
class ControlOutput:
    """One control step."""

    stamp: float  # s, source time of the odometry it used
    frame_stamp: float | None  # s, source time of the camera frame behind the perception it used
    steer: float  # front-wheel angle command, rad
    speed: float  # target speed, m/s
    c: float
    w: float
    desired: FloatArray  # [N, 3] desired trajectory z_d, map frame (empty for PilotNet)
    predicted: FloatArray  # [N + 1, 3] predicted states, map frame (empty for PilotNet)
    q_diag: tuple[float, ...]
    r_diag: tuple[float, ...]
    mpc: MpcStats | None
    stop_requested: bool  # the controller cannot go on: the daemon starts the minimum-risk stop
    compute_s: float  # s, time of this control step
    note: str | None = None  # why the step fell back or requested the stop
    candidate: CandidateDrive | None = None  # LVD-NMPC with candidates: the one driven and their inputs


class DrivingPolicy(Protocol):
    name: ClassVar[str]
    params: VehicleParams

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        """The output for a frame the policy does not look at (not fresh), or None: decode the frame
        and call `perceive`. Lets callers skip decoding frames the network would ignore."""
        ...

    def decode_scale(self, width: int, height: int) -> int:
        """The JPEG DCT-domain reduction (1, 2, 4 or 8) at which `perceive` wants a width x height
        camera frame decoded (`decode_camera_frame`); 1: full size."""
        ...

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput: ...

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput: ...

    def reset(self) -> None: ...


def decode_camera_frame(
    policy: DrivingPolicy, data: bytes | bytearray | memoryview, encoding: str, width: int, height: int
) -> Image:
    """A camera frame's bytes as `policy.perceive` takes them: raw "rgb8" as is, a JPEG decoded at the
    policy's DCT scale (ValueError for undecodable bytes, or a JPEG whose header declares another size
    than the message, checked before decoding). The daemon, its perception process, the
    re-run and the evaluation all decode through here, so they feed the network alike."""
    if encoding == "rgb8":
        return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
    check_frame_size(data, width, height)  # from the header, before anything is decoded
    return decode_jpeg(data, reduce=policy.decode_scale(width, height))


def empty_path() -> FloatArray:
    return np.zeros((0, 3))


def stop_output(state: VehicleState, perception: PerceptionOutput | None, t0: float, note: str) -> ControlOutput:
    return ControlOutput(
        stamp=state.stamp,
        frame_stamp=None if perception is None else perception.frame_stamp,
        steer=state.steer if math.isfinite(state.steer) else 0.0,
        speed=0.0,
        c=0.0 if perception is None else perception.c,
        w=0.0 if perception is None else perception.w,
        desired=empty_path(),
        predicted=empty_path(),
        q_diag=(),
        r_diag=(),
        mpc=None,
        stop_requested=True,
        compute_s=time.perf_counter() - t0,
        note=note,
    )


def lagged_command(last_command: float | None, measured: float, params: VehicleParams) -> float:
    """Where to start the next speed plan: the last commanded speed, but at most as far ahead of the
    measured speed as the powertrain's lag explains at full acceleration (so a car held back, e.g.
    by a minimum-risk stop, does not see its plan run away), and at least the measured speed minus
    the same lead when braking."""
    if last_command is None or not math.isfinite(last_command):
        return max(0.0, measured)
    lead = params.max_accel * params.speed_time_constant  # m/s: a first-order lag at full acceleration
    return max(0.0, min(max(last_command, measured - lead), measured + lead))


def max_curvature(params: VehicleParams) -> float:
    """The tightest path curvature of the kinematic bicycle at full lock, 1/m."""
    return math.tan(params.max_steer) / params.wheelbase


def speed_profile(v0: float, v_target: float, n: int, dt: float, params: VehicleParams) -> FloatArray:
    """Speeds at t + dt .. t + n dt: from v0 towards v_target at the preset's acceleration or
    deceleration limit (a desired trajectory the vehicle can follow, so the QP stays well posed)."""
    k = np.arange(1, n + 1) * dt
    v0 = max(0.0, v0)
    if v_target >= v0:
        out: FloatArray = np.minimum(v_target, v0 + params.max_accel * k)
    else:
        out = np.maximum(v_target, v0 - params.max_decel * k)
    return out
