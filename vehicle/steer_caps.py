"""The speed-dependent steering caps: one definition for the safety envelope and the MPC.

At speed v the front-wheel angle is capped by a lateral acceleration a (v^2 tan(delta) / L <= a,
so |delta| <= atan(a L / v^2)) and its rate by a lateral jerk j (v^2 d(delta)/dt / L <= j, so
|d delta / dt| <= j L / v^2): the presets' `max_lateral_accel` / `max_lateral_jerk`. Where a cap
is None, or below CAP_MIN_SPEED, the fixed lock and rate limit hold alone.

`angle_cap` and `rate_cap` are plain scalar arithmetic on floats, an absent cap passed as inf
(`lateral_limits`): the bridge's envelope calls them from Python, `control.mpc.cap_kernels` compiles
these same functions with numba for the MPC's per-step bounds (so both enforce one formula).
"""

from __future__ import annotations

import math

from vehicle.params import VehicleParams

# m/s: below it the caps are far beyond the lock (and v^2 may underflow, a / v^2 divide by zero)
CAP_MIN_SPEED = 0.1

__all__ = ["CAP_MIN_SPEED", "angle_cap", "lateral_limits", "rate_cap"]


def angle_cap(speed: float, lock: float, wheelbase: float, max_lateral_accel: float) -> float:
    """The largest |front-wheel angle| at `speed` (m/s), rad: `lock` (rad), or atan(a L / v^2) where
    that is lower. `max_lateral_accel` a in m/s^2 (inf: no cap); `wheelbase` L in m."""
    if speed < CAP_MIN_SPEED:
        return lock
    return min(lock, math.atan(max_lateral_accel * wheelbase / (speed * speed)))


def rate_cap(speed: float, rate: float, wheelbase: float, max_lateral_jerk: float) -> float:
    """The largest |front-wheel angle rate| at `speed` (m/s), rad/s: `rate` (rad/s), or j L / v^2
    where that is lower. `max_lateral_jerk` j in m/s^3 (inf: no cap); `wheelbase` L in m."""
    if speed < CAP_MIN_SPEED:
        return rate
    return min(rate, max_lateral_jerk * wheelbase / (speed * speed))


def lateral_limits(params: VehicleParams) -> tuple[float, float]:
    """(max_lateral_accel m/s^2, max_lateral_jerk m/s^3) of `params`, inf where None (no cap)."""
    a = params.max_lateral_accel
    j = params.max_lateral_jerk
    return (math.inf if a is None else a, math.inf if j is None else j)
