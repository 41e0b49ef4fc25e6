"""`lvd sim run`: the simulated vehicle in real time, on Zenoh and CAN.

`SimService` publishes what a real vehicle's sensors would (CameraFrame and Odometry on
`lvd/<vehicle>/...`, and the Route once at the start and then every `route_period` s so that a
late subscriber gets it), runs the simulated ECUs on a CAN bus through `EcuService` (python-can
virtual in-process by default, or socketcan) and steps the `Plant` from the ECUs' actuated values
(`steering.angle`, `powertrain.speed`) at `odometry_hz`. A controller (`CanBridge`, the daemon)
drives it exactly as it would drive the real vehicle.

Everything that is published is published on the event loop. Rendering and JPEG encoding (a few
ms) run off the loop in `asyncio.to_thread`, so the physics and odometry ticks stay on time; at
most one render is in flight and a camera tick that finds the previous render still running is
skipped and counted (latest wins, renders never queue).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import logging
import time
from dataclasses import dataclass

import zenoh

from bridge.can.bus import CanSettings, open_bus
from bridge.can.link import BusOpener
from bridge.runtime.aio import TASK_CANCEL_TIMEOUT, cancel_and_wait
from bridge.runtime.gc_pauses import freeze_startup_heap
from bridge.runtime.periodic import TickStats, ticks
from bridge.runtime.service import AsyncService
from bridge.sim.ecu_service import EcuService
from bridge.sim.vehicle import camera_frame, odometry_message, route_message, sigma_of
from bridge.wire.messages import CameraFrame, Odometry, Route
from bridge.zenoh.pubsub import Publisher
from bridge.zenoh.session import ZenohSettings, open_session
from perception.frames import JPEG_QUALITY, encode_jpeg
from vehicle.params import VehicleParams
from vehicle.sim.plant import Odometry as PlantOdometry
from vehicle.sim.routes import params_for, road
from vehicle.sim.standstill import StandstillJudge
from vehicle.sim.step import SimDrive, actuate
from vehicle.sim.world import Cause, Outcome, make_world

log = logging.getLogger(__name__)

DEFAULT_VEHICLE = "sim"
ROUTE_PERIOD = 1.0  # s between Route re-publications
PUBLISH_TIMES_KEPT = 2000  # camera frames whose publish time is kept (for latency benchmarks)


@dataclass
class SimCounters:
    camera: int = 0  # frames published
    camera_skipped: int = 0  # camera ticks skipped: the previous render was still running
    odometry: int = 0
    route: int = 0
    render_errors: int = 0


class SimService(AsyncService):
    """The simulated vehicle: world, plant, camera and ECUs, in real time."""

    def __init__(
        self,
        zenoh_settings: ZenohSettings,
        can_settings: CanSettings,
        route: str,
        seed: int = 0,
        *,
        vehicle: str = DEFAULT_VEHICLE,
        params: VehicleParams | None = None,
        camera_hz: float = 30.0,
        odometry_hz: float = 100.0,
        route_period: float = ROUTE_PERIOD,
        opener: BusOpener = open_bus,
        jpeg_quality: int = JPEG_QUALITY,
    ) -> None:
        """`jpeg_quality`: the camera's JPEG quality, 1..100 (lower: smaller frames and logs)."""
        if camera_hz <= 0 or odometry_hz <= 0 or route_period <= 0:
            raise ValueError("camera_hz, odometry_hz and route_period must be positive")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        self.jpeg_quality = jpeg_quality
        self.road = road(route)
        self.params = params or params_for(route)
        self.seed = seed
        self.vehicle = vehicle
        self.camera_hz = camera_hz
        self.odometry_hz = odometry_hz
        self.route_period = route_period
        self.zenoh_settings = zenoh_settings
        self.world = make_world(self.road, self.params, seed)
        drive = SimDrive.create(self.world, seed)
        self.noise, self.plant, self.camera = drive.noise, drive.plant, drive.camera
        self.sigma = sigma_of(self.noise)
        self.ecu_service = EcuService(can_settings, self.params, opener=opener)
        self.counters = SimCounters()
        # fault injection (the test bench's switches): False stops publishing that stream
        self.publish_camera = True
        self.publish_odometry = True
        self.publish_route = True
        self.publish_times: collections.OrderedDict[float, float] = collections.OrderedDict()  # stamp -> time.time()
        self.physics_ticks = TickStats()
        self.camera_ticks = TickStats()
        self.outcome = Outcome.RUNNING  # first terminal event seen (the simulation goes on)
        self._standstill = StandstillJudge(self.world)
        self._moved = False  # the car has been above standing speed once
        self.s = 0.0  # arc length along the route, m
        self.outcome_s: float | None = None  # m, the arc length at the first terminal event
        self._stack = contextlib.ExitStack()
        self._session: zenoh.Session | None = None
        self._camera_pub: Publisher[CameraFrame] | None = None
        self._odometry_pub: Publisher[Odometry] | None = None
        self._route_pub: Publisher[Route] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._render: asyncio.Task[None] | None = None
        self._t0 = 0.0
        self._last = 0.0

    @property
    def session(self) -> zenoh.Session | None:
        """The simulator's Zenoh session (fault injection: a sensor driver publishing garbage)."""
        return self._session

    @property
    def sim_time(self) -> float:
        """s since start, the plant's clock."""
        return self.plant.t

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._session = self._stack.enter_context(open_session(self.zenoh_settings))
            self._camera_pub = self._stack.enter_context(Publisher(self._session, self.vehicle, CameraFrame))
            self._odometry_pub = self._stack.enter_context(Publisher(self._session, self.vehicle, Odometry))
            self._route_pub = self._stack.enter_context(Publisher(self._session, self.vehicle, Route))
            # the simulated ECUs time their command stream: a full collection walking the start-up
            # heap (50-100 ms) would look like a CAN outage to them
            freeze_startup_heap()
            self._stack.callback(gc.unfreeze)
            await self.ecu_service.start()
        except BaseException:
            self._stack.close()
            raise
        self._t0 = self._last = loop.time()
        self._publish_odometry(self.plant.odometry())
        self._tasks = [
            loop.create_task(self._physics(), name="sim:physics"),
            loop.create_task(self._camera_loop(), name="sim:camera"),
            loop.create_task(self._route_loop(), name="sim:route"),
        ]

    async def close(self) -> None:
        await cancel_and_wait(self._tasks, TASK_CANCEL_TIMEOUT, "simulator tasks")
        self._tasks.clear()
        if self._render is not None:
            await asyncio.gather(self._render, return_exceptions=True)  # the thread cannot be cancelled
            self._render = None
        await self.ecu_service.close()
        self._camera_pub = self._odometry_pub = self._route_pub = None
        self._stack.close()  # publishers, then the session
        self._session = None

    # -- the loops ------------------------------------------------------------------------------

    async def _physics(self) -> None:
        steering, powertrain = self.ecu_service.steering, self.ecu_service.powertrain
        async for now in ticks(1.0 / self.odometry_hz, self.physics_ticks):
            dt = now - self._last
            if dt <= 0:
                continue
            self._last = now
            odo = actuate(self.plant, self.ecu_service.ecus, steering, powertrain, now, dt)
            self._publish_odometry(odo)
            self._check_world(dt)

    def _check_world(self, dt: float) -> None:
        self.s, outcome = self.world.judge(*self.plant.pose, self.plant.t, s_hint=self.s)
        # the fast trial's standstill rules: standing before a block is STOPPED; a stall after the car
        # has moved (not the wait for the daemon to start and engage) ends the drive as a TIMEOUT
        ended = self._standstill.update(self.plant.speed, self.s, dt)
        self._moved = self._moved or self._standstill.still_s == 0.0
        if outcome is Outcome.RUNNING and ended is Cause.STOPPED_BEFORE_BLOCK:
            outcome = Outcome.STOPPED
        elif outcome is Outcome.RUNNING and ended is Cause.STALL and self._moved:
            outcome = Outcome.TIMEOUT
        if self.outcome is Outcome.RUNNING and outcome is not Outcome.RUNNING:
            self.outcome = outcome
            self.outcome_s = self.s
            log.info("sim: %s at t = %.1f s, s = %.1f m", outcome.name, self.plant.t, self.s)

    async def _camera_loop(self) -> None:
        async for _ in ticks(1.0 / self.camera_hz, self.camera_ticks):
            if not self.publish_camera:
                continue
            if self._render is not None and not self._render.done():
                self.counters.camera_skipped += 1
                continue
            seq = self.counters.camera + self.counters.camera_skipped + self.counters.render_errors
            self._render = asyncio.get_running_loop().create_task(
                self._render_and_publish(self.plant.pose, self.plant.t, time.time(), seq)
            )

    async def _render_and_publish(self, pose: tuple[float, float, float], t: float, stamp: float, seq: int) -> None:
        try:
            jpeg = await asyncio.to_thread(self._render_jpeg, pose, t, seq)
        except Exception:
            self.counters.render_errors += 1
            log.exception("sim: rendering camera frame %d failed", seq)
            return
        if self._camera_pub is not None:
            self._camera_pub.publish(camera_frame(jpeg, self.camera.intrinsics, stamp, self.counters.camera))
            self.publish_times[stamp] = time.time()
            if len(self.publish_times) > PUBLISH_TIMES_KEPT:
                self.publish_times.popitem(last=False)
            self.counters.camera += 1

    def _render_jpeg(self, pose: tuple[float, float, float], t: float, frame: int) -> bytes:
        return encode_jpeg(self.camera.render_world(self.world, pose, t, frame), self.jpeg_quality)

    async def _route_loop(self) -> None:
        async for _ in ticks(self.route_period):
            if self._route_pub is not None and self.publish_route:
                self._route_pub.publish(route_message(self.road, self.params, time.time(), self.counters.route))
                self.counters.route += 1

    def _publish_odometry(self, odo: PlantOdometry) -> None:
        if self._odometry_pub is not None and self.publish_odometry:
            self._odometry_pub.publish(odometry_message(odo, self.sigma, time.time(), self.counters.odometry))
            self.counters.odometry += 1
