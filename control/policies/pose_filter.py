"""The pose the MPC starts from: odometry's noisy position smoothed by dead reckoning.

A localization fix is noisy from sample to sample (the simulator's passenger car: sigma 9 cm in x
and y at 50 Hz), while its speed and yaw rate are good. Started from the raw fix, the MPC at w ~ 1
(tight tracking, cheap inputs) re-plans a swerve for every sample's jump: on a straight route with
the candidate weights it steered the car into a 0.1 rad weave and one tick in six ran its QP past
RTI's 40 iterations (p99 1000+, the daemon's 40 ms deadline missed), while noiseless odometry kept
every tick within 40. The filter predicts the pose with the kinematic bicycle (speed, yaw rate and
the slip of the measured steering, `vehicle.model`) and pulls it towards each fix with a first-order
gain of time constant tau, so a fix's noise reaches the MPC scaled by sqrt(k / (2 - k)) (k =
1 - exp(-dt / tau); tau 0.2 s at 50 Hz: 0.22) and a real displacement within ~tau.

A fix that jumps more than `reset_distance` from the prediction (a relocalization, a route loop's
wrap in the simulator), a gap longer than `max_gap_s` or a stamp that does not advance re-starts
the filter at the fix (a repeat of the same stamp returns the last estimate unchanged).
"""

from __future__ import annotations

import math
from dataclasses import replace

from pydantic import BaseModel, ConfigDict, Field

from control.policies.interface import VehicleState
from vehicle.model import steer_to_slip
from vehicle.params import VehicleParams


class PoseFilterSettings(BaseModel):
    """The odometry smoothing of the state the MPC starts from."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    position_tau_s: float | None = Field(
        default=0.2, gt=0, description="time constant of the position's pull to the fix, s; None: raw fixes"
    )
    heading_tau_s: float = Field(default=0.1, gt=0, description="time constant of the heading's pull, s")
    max_gap_s: float = Field(default=0.5, gt=0, description="a longer gap between fixes restarts the filter, s")
    reset_distance: float = Field(
        default=2.0, gt=0, description="a fix this far from the prediction restarts the filter (a relocalization), m"
    )


class PoseFilter:
    """Dead reckoning corrected towards each odometry fix (see the module docstring)."""

    def __init__(self, params: VehicleParams, settings: PoseFilterSettings | None = None) -> None:
        self.params = params
        self.settings = settings or PoseFilterSettings()
        self._last: VehicleState | None = None  # the last raw fix
        self._estimate: VehicleState | None = None
        self.restarts = 0  # times the filter started again at a fix (gap, jump, stamp backwards)

    def reset(self) -> None:
        self._last = None
        self._estimate = None

    def update(self, fix: VehicleState) -> VehicleState:
        """The smoothed state for this fix (speed, yaw rate and steering are the fix's own)."""
        s = self.settings
        last, est = self._last, self._estimate
        if s.position_tau_s is None or not fix.finite:
            return fix
        if last is not None and est is not None and fix.stamp == last.stamp:
            return est
        self._last = fix
        dt = fix.stamp - last.stamp if last is not None else -1.0
        if last is None or est is None or not 0.0 < dt <= s.max_gap_s:
            return self._restart(fix, est is not None)
        # predict over dt from the previous estimate with the previous fix's speed, yaw rate and slip
        slip = float(steer_to_slip(last.steer, self.params))
        course = est.heading + slip
        x = est.x + last.speed * math.cos(course) * dt
        y = est.y + last.speed * math.sin(course) * dt
        heading = est.heading + last.yaw_rate * dt
        if math.hypot(fix.x - x, fix.y - y) > s.reset_distance:
            return self._restart(fix, True)
        k_pos = -math.expm1(-dt / s.position_tau_s)
        k_head = -math.expm1(-dt / s.heading_tau_s)
        # the heading error wrapped to (-pi, pi]: the fix's heading may carry another turn
        dh = math.remainder(fix.heading - heading, math.tau)
        out = replace(
            fix,
            x=x + k_pos * (fix.x - x),
            y=y + k_pos * (fix.y - y),
            heading=fix.heading - dh + k_head * dh,
        )
        self._estimate = out
        return out

    def _restart(self, fix: VehicleState, counted: bool) -> VehicleState:
        self._estimate = fix
        self.restarts += int(counted)
        return fix
