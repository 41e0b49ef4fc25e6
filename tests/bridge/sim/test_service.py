"""`SimService`: the simulated vehicle in real time, seen through Zenoh and driven over CAN."""

from __future__ import annotations

import asyncio
import math
import time
import uuid

import cv2
import numpy as np
import pytest

from bridge.can.bus import CanSettings
from bridge.can.can_bridge import CanBridge
from bridge.can.safety import ActuatorRequest
from bridge.sim.service import SimService
from bridge.wire.messages import CameraFrame, Odometry, Route
from bridge.zenoh.pubsub import LatestSubscriber
from bridge.zenoh.session import ZenohSettings, free_loopback_port, open_session
from tests.waiting import wait_until_async
from vehicle.can_db import EcuState
from vehicle.sim.routes import road
from vehicle.sim.standstill import STILL_S
from vehicle.sim.world import Box, Outcome, StaticObstacle

pytestmark = pytest.mark.realtime

ROUTE = "model-s-bend"
WINDOW = 2.0  # s of measured streaming
STEER = 0.02  # rad
SPEED = 1.0  # m/s


async def test_sim_service_streams_and_is_driven_through_the_ecus() -> None:
    vehicle = f"sim{uuid.uuid4().hex[:8]}"
    port = free_loopback_port()
    can_settings = CanSettings(interface="virtual", channel=f"lvd-sim-{uuid.uuid4().hex[:8]}")
    service = SimService(
        ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]),
        can_settings,
        ROUTE,
        seed=2,
        vehicle=vehicle,
        camera_hz=30.0,
        odometry_hz=100.0,
    )
    async with asyncio.timeout(30):
        await service.start()
        try:
            with open_session(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])) as session:
                async with (
                    LatestSubscriber(session, vehicle, CameraFrame) as camera,
                    LatestSubscriber(session, vehicle, Odometry) as odometry,
                    LatestSubscriber(session, vehicle, Route) as route,
                ):
                    bridge = CanBridge(can_settings, service.params)
                    await bridge.start()
                    try:
                        await wait_until_async(
                            lambda: odometry.received > 0 and camera.received > 0, what="camera and odometry"
                        )
                        first = await odometry.next(timeout=1.0)
                        await wait_until_async(bridge.engage, interval=0.02, what="the bridge to engage")
                        bridge.request(ActuatorRequest(steer_angle=STEER, speed=SPEED))

                        c0, o0, t0 = camera.received, odometry.received, time.monotonic()
                        late_route = await route.next(timeout=2.5)  # subscribed after the start
                        await asyncio.sleep(WINDOW - (time.monotonic() - t0))  # kept: the rates' window
                        elapsed = time.monotonic() - t0
                        camera_rate = (camera.received - c0) / elapsed
                        odometry_rate = (odometry.received - o0) / elapsed
                        last = odometry.latest
                        frame = camera.latest
                        eps, pt = service.ecu_service.steering, service.ecu_service.powertrain
                        eps_state, pt_state = eps.state, pt.state
                        eps_angle, pt_speed = eps.angle, pt.speed
                    finally:
                        await bridge.close()
        finally:
            await service.close()

    assert abs(camera_rate - 30.0) < 0.25 * 30.0, camera_rate
    assert abs(odometry_rate - 100.0) < 0.25 * 100.0, odometry_rate
    assert service.physics_ticks.missed < 10
    # the route, for a subscriber that came late
    assert late_route.route_id == ROUTE
    assert len(late_route.waypoints) >= 2
    assert late_route.waypoints[-1].s == road(ROUTE).length
    # camera frames are JPEGs of 640x360 with intrinsics
    assert frame is not None and frame.intrinsics is not None
    image = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (360, 640, 3)
    # actuation went through the ECUs into the plant
    assert eps_state is EcuState.ACTIVE and pt_state is EcuState.ACTIVE
    assert abs(eps_angle - STEER) < 0.005
    assert pt_speed > 0.5 * SPEED
    assert last is not None
    assert last.speed > 0.5 * SPEED
    moved = math.hypot(last.x - first.x, last.y - first.y)
    assert moved > 0.5 * SPEED * 1.0, moved
    assert last.seq > first.seq
    # closed cleanly: nothing left running
    assert all(t.done() for t in asyncio.all_tasks() if t.get_name().startswith("sim:"))
    assert not service.ecu_service.link.connected


async def test_standing_before_a_wall_ends_the_drive_as_stopped() -> None:
    """The fast trial's standstill rule in the real-time simulator: a car standing still within
    five lengths of a blocking wall has STOPPED (the transport trial and `lvd demo` end on it)."""
    service = SimService(
        ZenohSettings(listen=[f"tcp/127.0.0.1:{free_loopback_port()}"]),
        CanSettings(interface="virtual", channel=f"lvd-sim-{uuid.uuid4().hex[:8]}"),
        "straight",
        seed=2,
        vehicle=f"sim{uuid.uuid4().hex[:8]}",
        camera_hz=5.0,
    )
    service.world.static[:] = [StaticObstacle(Box(15.0, 0.0, 0.0, 1.0, 8.0, 1.0), 15.0, 0.0, True)]
    service.world.dynamic.clear()
    async with asyncio.timeout(30):
        await service.start()
        try:
            await asyncio.sleep(STILL_S - 1.0)
            early = service.outcome  # nobody drives the car: it stands at the start, 11 m before the wall
            await wait_until_async(lambda: service.outcome is not Outcome.RUNNING, what="the outcome")
        finally:
            await service.close()
    assert early is Outcome.RUNNING
    assert service.outcome is Outcome.STOPPED and service.outcome_s == pytest.approx(0.0, abs=0.5)
