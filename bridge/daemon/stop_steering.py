"""The steering of the minimum-risk stop: along the route, not held at its last angle.

Held, the angle that took the car into a bend keeps turning it after the bend ends (on a curve
exit the car leaves the road while it brakes). While the envelope stops the car, the supervision
task (every control period, apart from the control steps, which may be the failing part) asks
for the pure-pursuit angle towards the route a lookahead ahead of the car, from the latest
odometry and the route; the envelope rate-limits it as any other request. Without fresh
odometry or a route there is nothing to steer by, and the angle is held.
"""

from __future__ import annotations

import math

import numpy as np

from control.policies.interface import RouteView
from vehicle.params import VehicleParams

LOOKAHEAD_S = 1.0  # s of travel to the pure-pursuit target (at least two wheelbases)
MAX_LOOKAHEAD = 30.0  # m
PROJECTION_WINDOW = 50.0  # m of arc length searched around the last projection


class StopSteering:
    """Pure pursuit on the route for the stop (the projection searched near the last one)."""

    def __init__(self, params: VehicleParams) -> None:
        self.params = params
        self._hint: float | None = None
        self._route: RouteView | None = None

    def angle(self, x: float, y: float, heading: float, speed: float, route: RouteView) -> float:
        """Front-wheel angle (rad, + left, within the preset's lock) that steers the car at (x, y,
        heading) towards the route `LOOKAHEAD_S` of travel ahead."""
        p = self.params
        if route is not self._route:
            self._route, self._hint = route, None
        path = route.path
        window = PROJECTION_WINDOW if self._hint is not None else np.inf
        s0 = float(path.project(np.array([x, y]), self._hint, window))
        self._hint = s0
        lookahead = min(MAX_LOOKAHEAD, max(2.0 * p.wheelbase, LOOKAHEAD_S * abs(speed)))
        tx, ty, _ = path.sample(s0 + lookahead)
        alpha = math.atan2(float(ty) - y, float(tx) - x) - heading
        dist = max(math.hypot(float(tx) - x, float(ty) - y), 1e-3)
        curvature = 2.0 * math.sin(alpha) / dist  # the arc through the target, tangent to the heading
        angle = math.atan(curvature * p.wheelbase)
        return max(-p.max_steer, min(p.max_steer, angle))
