"""PilotNet: one frame to a steering angle and a speed (NVIDIA's end-to-end baseline)."""

from __future__ import annotations

import math
import time
from typing import ClassVar, Protocol

from control.policies.interface import (
    ControlOutput,
    Image,
    PerceptionOutput,
    RouteView,
    VehicleState,
    empty_path,
    stop_output,
)
from vehicle.model import steer_to_slip
from vehicle.params import VehicleParams


class PilotNetLike(Protocol):
    def on_frame(self, image_rgb: Image, stamp: float) -> tuple[float, float | None]:
        """(steering angle, rad; speed as a fraction of the top speed, None if the net has none)."""
        ...


STOP_FRACTION = 0.02  # of the top speed (0.6 m/s on the passenger car): below it the net means "stop"


class PilotNetPolicy:
    """PilotNet (Bojarski et al.): the image maps straight to a steering angle and a speed. As in the
    paper's comparison, the steering command moves towards the network's output in fixed increments
    and the speed follows a proportional feedback law with gain K = 1.6 towards the speed the
    network asks for (below `STOP_FRACTION` of the top speed: a stop). A steering-only network
    (weights from before the speed output) drives at `cruise_fraction` of the top speed."""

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
        steer, speed = self.net.on_frame(image, frame_stamp)
        steer = float(steer)
        p = self.params
        c = math.sin(float(steer_to_slip(steer, p))) / p.cg_to_rear if math.isfinite(steer) else math.nan
        w = self.cruise_fraction if speed is None else float(speed)
        return PerceptionOutput(frame_stamp, c, w, time.perf_counter() - t0, steer=steer)

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        t0 = time.perf_counter()
        if perception is None or perception.steer is None:
            return stop_output(state, perception, t0, "no network output yet")
        if not (math.isfinite(perception.steer) and math.isfinite(perception.w)):
            return stop_output(state, perception, t0, "non-finite network output")
        p = self.params
        target = min(p.max_steer, max(-p.max_steer, perception.steer))
        step = min(self.steer_increment, abs(target - self._steer))
        self._steer += math.copysign(step, target - self._steer)
        # the P law gives an acceleration from the measured speed; it is integrated into the speed
        # setpoint the powertrain follows (integrating from the measured speed would stall on its lag)
        fraction = min(1.0, max(0.0, perception.w))
        cruise = 0.0 if fraction < STOP_FRACTION else fraction * p.max_speed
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
            desired=empty_path(),
            predicted=empty_path(),
            q_diag=(),
            r_diag=(),
            mpc=None,
            stop_requested=False,
            compute_s=time.perf_counter() - t0,
        )
