"""The daemon's odometry and route inputs: the latest of each and a short odometry history.

Execution context: the event loop. The task `daemon:odometry` (`run_odometry`) takes the
subscriber's messages, feeds the health monitor, logs them and keeps them; the route arrives on a
Zenoh thread (`on_route`: decoded and its view built there, off the loop) and is kept on the loop. The
perception and control threads read them through `latest()` and `odometry_at()`: the three
values are written and read under one lock (`_lock`), so a thread never sees a torn update or a
history being appended to.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import threading
import time

from bridge.can.ecu_status import EcuStatusMonitor
from bridge.daemon.core import Core
from bridge.daemon.health import SPEED_MISMATCH
from bridge.daemon.odometry_checks import OdometryChecks, SpeedCrossCheck
from bridge.daemon.route_view import route_view
from bridge.wire.messages import Odometry, Route
from bridge.zenoh.pubsub import LatestSubscriber
from control.policies.interface import RouteView, VehicleState
from vehicle.can_db import POWERTRAIN_STATUS

ODOMETRY_HISTORY = 64  # odometry messages kept to pair a frame with the state at its stamp


def vehicle_state(odo: Odometry, ecus: EcuStatusMonitor) -> VehicleState:
    """The state a policy step takes: the odometry and the measured steering angle (any thread:
    the ECU status is a frozen value the loop replaces whole)."""
    steering = ecus.steering
    steer = steering.value if steering is not None else 0.0
    return VehicleState(odo.stamp, odo.x, odo.y, odo.heading, odo.speed, odo.yaw_rate, steer)


class Inputs:
    """The latest odometry and route (loop-owned; read by other threads under the lock)."""

    def __init__(self, core: Core) -> None:
        self._core = core
        self._lock = threading.Lock()  # guards the three below: the loop writes, threads read
        self._odometry: Odometry | None = None
        self._history: collections.deque[Odometry] = collections.deque(maxlen=ODOMETRY_HISTORY)
        self._route: RouteView | None = None
        self._route_msg: Route | None = None  # the last message, to spot a change (under _route_build_lock)
        self._route_build_lock = threading.Lock()
        self._checks = OdometryChecks()  # loop only: reverse and teleport
        self._speed_check = SpeedCrossCheck()  # loop only: against the powertrain ECU's speed

    def latest(self) -> tuple[Odometry | None, RouteView | None]:
        """Any thread: the newest odometry and route."""
        with self._lock:
            return self._odometry, self._route

    @property
    def odometry(self) -> Odometry | None:
        with self._lock:
            return self._odometry

    def set_odometry(self, msg: Odometry) -> None:
        """Loop: the newest odometry (the daemon's odometry task; a test may inject one)."""
        with self._lock:
            self._odometry = msg
            self._history.append(msg)

    def odometry_at(self, stamp: float) -> Odometry | None:
        """Any thread: the newest odometry not newer than `stamp` (the state when the frame was
        taken); the oldest one kept if all are newer."""
        with self._lock:
            history = tuple(self._history)
        for msg in reversed(history):
            if msg.stamp <= stamp:
                return msg
        return history[0] if history else None

    async def run_odometry(self, sub: LatestSubscriber[Odometry]) -> None:
        """Loop task `daemon:odometry`."""
        core = self._core
        loop = asyncio.get_running_loop()
        while True:
            msg = await sub.next()
            rebased = self._checks.rebased
            reason = self._checks.check(msg)
            if reason is not None:  # counted, and it does not refresh the input: a stream of them goes stale
                core.health["odometry"].on_invalid(reason)
                if reason != "teleport" or self._checks.run_length == 1:  # one event a jump, not a sample
                    core.event("warning", "odometry", f"odometry {msg.seq} rejected: {reason}")
                continue
            if self._checks.rebased != rebased:
                core.event("warning", "odometry", f"odometry followed to a new position (x {msg.x:.1f}, y {msg.y:.1f})")
            now = time.monotonic()
            core.health["odometry"].on_message(now)
            self.set_odometry(msg)
            if core.log is not None:
                core.log.write(msg)
            ecus = core.bridge.status
            powertrain = ecus.powertrain
            alive = powertrain is not None and ecus.alive(POWERTRAIN_STATUS, loop.time())
            detail = self._speed_check.update(now, msg.speed, powertrain.value if alive and powertrain else None)
            if detail is not None:
                core.health.raise_fault(SPEED_MISMATCH, now, detail)

    def on_route(self, msg: Route) -> None:
        """The route subscriber's callback, on a Zenoh thread (`on_thread`): a changed route's
        view is built here, off the event loop (a 1e5-waypoint route took 212 ms to build there,
        starving the loop's CAN bookkeeping), and the result posted to the loop."""
        route: RouteView | None = None
        error: str | None = None
        with self._route_build_lock:  # Zenoh may call back on more than one thread
            last = self._route_msg
            changed = last is None or msg.waypoints != last.waypoints
            if changed:
                try:
                    route = route_view(msg)
                except ValueError as exc:
                    error = str(exc)  # not remembered: its repeats are refused again
            if error is None:
                self._route_msg = msg
        loop = self._core.loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: the daemon is shutting down
                loop.call_soon_threadsafe(self._route_arrived, msg, changed, route, error)

    def _route_arrived(self, msg: Route, changed: bool, route: RouteView | None, error: str | None) -> None:
        """Loop: a route message (its view built on the Zenoh thread): the health, the log, the swap."""
        core = self._core
        if error is not None:
            core.health["route"].on_invalid("degenerate")
            core.event("warning", "route", f"route {msg.route_id!r} rejected: {error}")
            return
        if changed and route is not None:
            with self._lock:
                self._route = route
            core.event("info", "route", f"route {msg.route_id!r}: {len(msg.waypoints)} waypoints")
            if core.log is not None:
                core.log.write(msg)
        core.health["route"].on_message(time.monotonic())
