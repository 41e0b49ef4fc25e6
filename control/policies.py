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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from control.dwa import Dwa, DwaSettings
from control.mpc import Mpc, MpcSettings, MpcStats
from control.reference import Path, align_heading
from perception.frames import dct_scale, decode_jpeg
from perception.geometry import vision_dynamics_term
from vehicle.model import steer_to_slip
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
    """The global reference route z_ref as a polyline (map frame)."""

    route_id: str
    path: Path

    @classmethod
    def from_points(cls, route_id: str, points: NDArray[np.float64]) -> RouteView:
        return cls(route_id, Path(points))

    @property
    def xy(self) -> FloatArray:
        return self.path.points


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


class DrivingPolicy(Protocol):
    name: ClassVar[str]
    params: VehicleParams

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        """The output for a frame the policy does not look at (not fresh), or None: decode the frame
        and call `perceive`. Lets callers skip decoding frames the network would ignore."""
        ...

    def decode_scale(self, width: int, height: int) -> int:
        """The JPEG DCT-domain reduction (1, 2, 4 or 8) at which `perceive` wants a width x height
        camera frame decoded (`decode_frame`); 1: full size."""
        ...

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput: ...

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput: ...

    def reset(self) -> None: ...


def decode_frame(
    policy: DrivingPolicy, data: bytes | bytearray | memoryview, encoding: str, width: int, height: int
) -> Image:
    """A camera frame's bytes as `policy.perceive` takes them: raw "rgb8" as is, a JPEG decoded at the
    policy's DCT scale (ValueError for undecodable bytes). The daemon, its perception process, the
    re-run and the evaluation all decode through here, so they feed the network alike."""
    if encoding == "rgb8":
        return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
    return decode_jpeg(data, reduce=policy.decode_scale(width, height))


def _empty() -> FloatArray:
    return np.zeros((0, 3))


def _stop(state: VehicleState, perception: PerceptionOutput | None, t0: float, note: str) -> ControlOutput:
    return ControlOutput(
        stamp=state.stamp,
        frame_stamp=None if perception is None else perception.frame_stamp,
        steer=state.steer if math.isfinite(state.steer) else 0.0,
        speed=0.0,
        c=0.0 if perception is None else perception.c,
        w=0.0 if perception is None else perception.w,
        desired=_empty(),
        predicted=_empty(),
        q_diag=(),
        r_diag=(),
        mpc=None,
        stop_requested=True,
        compute_s=time.perf_counter() - t0,
        note=note,
    )


class _MpcTracker:
    """The MPC shared by LVD-NMPC and DWA-NMPC: tracks a desired trajectory in the map frame."""

    def __init__(self, params: VehicleParams, settings: MpcSettings) -> None:
        self.params = params
        self.settings = settings
        self.mpc = Mpc(params, settings)
        self._lock = threading.Lock()  # one tick at a time (the daemon may call from a worker thread)

    @property
    def horizon_s(self) -> float:
        return self.settings.horizon_steps * self.settings.dt

    def reset(self) -> None:
        with self._lock:
            self.mpc.reset()

    def track(
        self,
        state: VehicleState,
        perception: PerceptionOutput | None,
        desired: FloatArray,
        c: float,
        w: float,
        h: FloatArray | None,
        t0: float,
    ) -> ControlOutput:
        with self._lock:
            result = self.mpc.step(state.pose, desired, w=w, h=h)
            problem = self.mpc.last_problem
            q_diag = () if problem is None else tuple(float(v) for v in problem.q_diag)
            r_diag = () if problem is None else tuple(float(v) for v in problem.r_diag)
        stats = result.stats
        return ControlOutput(
            stamp=state.stamp,
            frame_stamp=None if perception is None else perception.frame_stamp,
            steer=float(result.steer),
            speed=float(result.speed),
            c=c,
            w=w,
            desired=desired,
            predicted=result.states,
            q_diag=q_diag,
            r_diag=r_diag,
            mpc=stats,
            stop_requested=stats.stop_requested,
            compute_s=time.perf_counter() - t0,
            note=stats.fallback_reason,
        )


class LvdNmpcPolicy:
    """LVD-NMPC: the vision dynamics network gives (c, w); they give the desired trajectory z_d,
    the weights Q = diag(w), R = diag(1 - w) and the correction h; the sequentially linearized MPC
    tracks it.

    z_d = z_ref + z_c (the paper's equation): z_ref is the route ahead of the vehicle's projection
    at the planned speeds (w v_max, reached at the preset's acceleration); z_c is the vision's
    deviation from it, in the vehicle frame: the arc of the vision curvature c minus the arc of the
    route's own curvature over the horizon, both travelled at those speeds from the vehicle's pose.
    Where the vision agrees with the route, z_d is the route, so a drift off the centreline is
    corrected (a bare arc from the pose never comes back); in front of an obstacle the vision's
    curvature departs from the route's and z_d bends away by the difference.

    `frame_period`: the network's memory was trained on frames this far apart (the weight file's
    `camera_hz`); a faster camera's frames in between are skipped (`PerceptionOutput.fresh`).
    `input_size`: the network's (width, height); given, JPEG frames are decoded at the DCT scale
    that leaves it (`perception.frames.dct_scale`), else at full size."""

    name: ClassVar[str] = "lvd-nmpc"

    def __init__(
        self,
        params: VehicleParams,
        perception: LvdPerceptionLike,
        mpc_settings: MpcSettings | None = None,
        *,
        h_gains: tuple[float, float, float] = (0.0, 0.0, 0.0),
        frame_period: float | None = None,
        input_size: tuple[int, int] | None = None,
    ) -> None:
        self.params = params
        self.perception = perception
        self.input_size = input_size
        self.tracker = _MpcTracker(params, mpc_settings or MpcSettings())
        self.h_gains = h_gains  # (k_x, k_y, k_rho) of the vision dynamics term; 0: the nominal model alone
        self.frame_period = frame_period  # s between the frames the network sees; None: every frame
        self._speed_cmd: float | None = None  # the last commanded speed, m/s
        self._last: PerceptionOutput | None = None  # the last fresh vision output
        self._hint: float | None = None  # arc length of the vehicle's last projection on the route, m

    def reset(self) -> None:
        self.perception.reset()
        self.tracker.reset()
        self._speed_cmd = None
        self._last = None
        self._hint = None

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        last = self._last
        # 0.75: a frame a little early (camera jitter) still counts as the next one
        period = self.frame_period
        if last is not None and period is not None and 0.0 <= frame_stamp - last.frame_stamp < 0.75 * period:
            return PerceptionOutput(last.frame_stamp, last.c, last.w, 0.0, fresh=False)
        return None

    def decode_scale(self, width: int, height: int) -> int:
        return 1 if self.input_size is None else dct_scale(width, height, *self.input_size)

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        t0 = time.perf_counter()
        skipped = self.skip(frame_stamp)
        if skipped is not None:
            return skipped
        out = self.perception.on_frame(image, frame_stamp, _memory_state(state), route.xy)
        self._last = PerceptionOutput(frame_stamp, float(out.c), float(out.w), time.perf_counter() - t0)
        return self._last

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        t0 = time.perf_counter()
        if perception is None:
            return _stop(state, perception, t0, "no vision output yet")
        if not (math.isfinite(perception.c) and math.isfinite(perception.w)):
            return _stop(state, perception, t0, "non-finite vision output")
        p, ms = self.params, self.tracker.settings
        c = min(max_curvature(p), max(-max_curvature(p), perception.c))  # what the steering can do
        w = min(1.0, max(0.0, perception.w))
        # the profile starts at the speed last commanded: the powertrain lags (0.6 s on the passenger
        # car), so starting it at the measured speed would ask for almost no acceleration
        v0 = lagged_command(self._speed_cmd, state.speed, p)
        speeds = speed_profile(v0, w * p.max_speed, ms.horizon_steps, ms.dt, p)
        desired = self._desired(state, route, c, speeds, ms.dt)
        k_x, k_y, k_rho = self.h_gains
        h = vision_dynamics_term(c, w, k_x, k_y, k_rho)
        out = self.tracker.track(state, perception, desired, perception.c, w, h, t0)
        self._speed_cmd = out.speed if math.isfinite(out.speed) else None
        return out

    def _desired(self, state: VehicleState, route: RouteView, c: float, speeds: FloatArray, dt: float) -> FloatArray:
        """z_d = z_ref + z_c, [N, 3] in the map frame (see the class docstring)."""
        path = route.path
        window = max(4.0 * self.params.max_speed, 10.0 * self.params.length)  # m around the last projection
        s0 = float(path.project(np.array(state.pose[:2]), self._hint, window if self._hint is not None else np.inf))
        self._hint = s0
        ref = path.sample(s0 + np.cumsum(speeds * dt))
        ref[:, 2] = align_heading(ref[:, 2], state.heading)
        # the route's mean curvature over the horizon: tangent change over arc length (exact on an arc)
        travel = float(speeds.sum() * dt)
        travel -= float(speeds[0] * dt)  # ref[0] is already one step ahead
        c_ref = float(ref[-1, 2] - ref[0, 2]) / travel if travel > 1e-3 else 0.0
        dev = arc_trajectory(c, speeds, dt) - arc_trajectory(c_ref, speeds, dt)  # vehicle frame
        ch, sh = math.cos(state.heading), math.sin(state.heading)
        out = ref.copy()
        out[:, 0] += ch * dev[:, 0] - sh * dev[:, 1]
        out[:, 1] += sh * dev[:, 0] + ch * dev[:, 1]
        out[:, 2] += dev[:, 2]
        return out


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


def arc_trajectory(c: float, speeds: FloatArray, dt: float) -> FloatArray:
    """[n, 3] states (x, y, heading) in the vehicle frame along the arc of curvature c, travelled
    at `speeds` (the paper's desired path of `perception.geometry.desired_path`, with a speed
    profile instead of a constant speed)."""
    s = np.cumsum(speeds * dt)  # arc length, m
    theta = c * s
    x = s * np.sinc(theta / np.pi)  # sin(c s) / c, exact at c = 0
    y = s * 0.5 * theta * np.sinc(theta / (2 * np.pi)) ** 2  # (1 - cos(c s)) / c
    out: FloatArray = np.column_stack((x, y, theta))
    return out


class LvdPerceptionLike(Protocol):
    """What LVD-NMPC needs of `perception.inference.LvdPerception`."""

    def on_frame(
        self,
        image_rgb: Image,
        stamp: float,
        state: tuple[float, float, float, float, float],
        route_xy_world: FloatArray,
    ) -> _CwOutput: ...

    def reset(self) -> None: ...


class _CwOutput(Protocol):
    @property
    def c(self) -> float: ...

    @property
    def w(self) -> float: ...


def _memory_state(state: VehicleState) -> tuple[float, float, float, float, float]:
    return (state.x, state.y, state.heading, state.speed, state.steer)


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
        obstacle_memory_s: float = 1.0,
    ) -> None:
        self.params = params
        self.detector = detector
        mpc_s = mpc_settings or MpcSettings()
        self.tracker = _MpcTracker(params, mpc_s)
        dwa_s = dwa_settings or DwaSettings(horizon_steps=mpc_s.horizon_steps, dt=mpc_s.dt)
        self.dwa = Dwa(params, dwa_s)
        self.obstacle_memory_s = obstacle_memory_s  # s, detections kept this long (the detector misses some frames)
        self._seen: list[tuple[float, FloatArray]] = []
        self._hint: float | None = None
        self._command: tuple[float, float] | None = None  # the last planned (v, omega)

    def reset(self) -> None:
        self.tracker.reset()
        self._seen.clear()
        self._hint = None
        self._command = None

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        return None  # the detector looks at every frame

    def decode_scale(self, width: int, height: int) -> int:
        return 1  # the detector's thresholds are tuned on full-size frames

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        t0 = time.perf_counter()
        world = np.asarray(self.detector(image, state.pose), dtype=float).reshape(-1, 3)
        return PerceptionOutput(frame_stamp, 0.0, 0.0, time.perf_counter() - t0, obstacles=world)

    def _obstacles(self, perception: PerceptionOutput) -> FloatArray:
        if not self._seen or self._seen[-1][0] != perception.frame_stamp:
            self._seen.append((perception.frame_stamp, perception.obstacles))
        cutoff = perception.frame_stamp - self.obstacle_memory_s
        self._seen = [(t, o) for t, o in self._seen if t >= cutoff]
        return np.concatenate([o for _, o in self._seen]) if self._seen else np.zeros((0, 3))

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        t0 = time.perf_counter()
        if perception is None:
            return _stop(state, perception, t0, "no detections yet")
        obstacles = self._obstacles(perception)
        # the dynamic window is centred on the last command (the actuators' setpoints), not on the
        # measured speed: with the powertrain's lag the measured one would cap the acceleration
        if self._command is None:
            speed, slip = state.speed, float(steer_to_slip(state.steer, self.params))
        else:
            speed, slip = lagged_command(self._command[0], state.speed, self.params), self._command[1]
        plan = self.dwa.plan(state.pose, (speed, slip), route.path, obstacles, path_hint=self._hint)
        self._hint = float(route.path.project(np.array(state.pose[:2]), self._hint, np.inf))
        w = min(1.0, max(0.0, plan.speed / self.params.max_speed))
        c = math.sin(plan.slip) / self.params.cg_to_rear  # curvature of the chosen constant command
        out = self.tracker.track(state, perception, plan.desired, c, w, None, t0)
        self._command = (plan.speed, plan.slip)
        if plan.blocked:
            return _replace_note(out, "every DWA sample collides: braking")
        return out


def _replace_note(out: ControlOutput, note: str) -> ControlOutput:
    return ControlOutput(**{**out.__dict__, "note": note})


class PilotNetLike(Protocol):
    def on_frame(self, image_rgb: Image, stamp: float) -> float: ...


class PilotNetPolicy:
    """PilotNet (Bojarski et al.): the image maps straight to a steering angle. As in the paper's
    comparison, the steering command moves towards the network's output in fixed increments and
    the speed follows a proportional feedback law with gain K = 1.6 towards the cruise speed."""

    name: ClassVar[str] = "pilotnet"

    def __init__(
        self,
        params: VehicleParams,
        net: PilotNetLike,
        *,
        cruise_fraction: float = 0.5,
        speed_gain: float = 1.6,  # 1/s, the paper's K
        steer_increment: float = math.radians(0.5),  # rad per control step (0.01 deg in the paper's
        # hall car at its servo's rate; at 50 Hz that would take 40 s to reach full lock, so scaled)
        control_period: float = 0.02,  # s
    ) -> None:
        self.params = params
        self.net = net
        self.cruise_fraction = cruise_fraction
        self.speed_gain = speed_gain
        self.steer_increment = steer_increment
        self.control_period = control_period
        self._steer = 0.0
        self._speed = 0.0  # the speed setpoint, m/s

    def reset(self) -> None:
        self._steer = 0.0
        self._speed = 0.0

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        return None  # PilotNet looks at every frame

    def decode_scale(self, width: int, height: int) -> int:
        return 1  # trained on full-size frames resized by its own preprocessing

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        t0 = time.perf_counter()
        steer = float(self.net.on_frame(image, frame_stamp))
        p = self.params
        c = math.sin(float(steer_to_slip(steer, p))) / p.cg_to_rear if math.isfinite(steer) else math.nan
        return PerceptionOutput(frame_stamp, c, self.cruise_fraction, time.perf_counter() - t0, steer=steer)

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        t0 = time.perf_counter()
        if perception is None or perception.steer is None:
            return _stop(state, perception, t0, "no network output yet")
        if not math.isfinite(perception.steer):
            return _stop(state, perception, t0, "non-finite network output")
        p = self.params
        target = min(p.max_steer, max(-p.max_steer, perception.steer))
        step = min(self.steer_increment, abs(target - self._steer))
        self._steer += math.copysign(step, target - self._steer)
        # the P law gives an acceleration from the measured speed; it is integrated into the speed
        # setpoint the powertrain follows (integrating from the measured speed would stall on its lag)
        cruise = self.cruise_fraction * p.max_speed
        accel = min(p.max_accel, max(-p.max_decel, self.speed_gain * (cruise - state.speed)))
        speed = min(cruise, max(0.0, self._speed + accel * self.control_period))  # no wind-up past cruise
        self._speed = speed
        c = math.sin(float(steer_to_slip(self._steer, p))) / p.cg_to_rear
        return ControlOutput(
            stamp=state.stamp,
            frame_stamp=perception.frame_stamp,
            steer=self._steer,
            speed=speed,
            c=c,
            w=speed / p.max_speed,
            desired=_empty(),
            predicted=_empty(),
            q_diag=(),
            r_diag=(),
            mpc=None,
            stop_requested=False,
            compute_s=time.perf_counter() - t0,
        )


__all__ = [
    "POLICY_NAMES",
    "ControlOutput",
    "DrivingPolicy",
    "DwaNmpcPolicy",
    "LvdNmpcPolicy",
    "PerceptionOutput",
    "PilotNetPolicy",
    "RouteView",
    "VehicleState",
]
