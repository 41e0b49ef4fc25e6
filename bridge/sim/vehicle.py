"""Bus messages of the simulated vehicle, shared by its recorder (`bridge.sim.record`) and its
real-time service (`bridge.sim.service`): camera, odometry and route messages (the frames' JPEG
encoding is `perception.frames.encode_jpeg`).
The vehicle itself and its command frames are `vehicle.sim.step`'s."""

from __future__ import annotations

from bridge.wire.messages import CameraFrame, CameraIntrinsics, Odometry, Route, Sigma, Waypoint
from vehicle.camera import Intrinsics
from vehicle.params import VehicleParams
from vehicle.sim.plant import Odometry as PlantOdometry
from vehicle.sim.plant import OdometryNoise
from vehicle.sim.routes import Road


def sigma_of(noise: OdometryNoise) -> Sigma:
    return Sigma(x=noise.x, y=noise.y, heading=noise.heading, speed=noise.speed, yaw_rate=noise.yaw_rate)


def camera_intrinsics(k: Intrinsics) -> CameraIntrinsics:
    return CameraIntrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy)


def camera_frame(jpeg: bytes, intrinsics: Intrinsics, stamp: float, seq: int) -> CameraFrame:
    return CameraFrame(
        stamp=stamp,
        seq=seq,
        width=intrinsics.width,
        height=intrinsics.height,
        intrinsics=camera_intrinsics(intrinsics),
        data=jpeg,
    )


def odometry_message(odo: PlantOdometry, sigma: Sigma, stamp: float, seq: int) -> Odometry:
    return Odometry(
        stamp=stamp,
        seq=seq,
        x=odo.x,
        y=odo.y,
        heading=odo.heading,
        speed=odo.speed,
        yaw_rate=odo.yaw_rate,
        sigma=sigma,
    )


def route_message(road: Road, params: VehicleParams, stamp: float, seq: int) -> Route:
    """The route as the simulated vehicle publishes it: its waypoints with the road's map data
    (the width there and the route's speed limit), as a car's navigation map would give them."""
    wps = road.vehicle_waypoints(params)
    width = road.width_at(wps[:, 2])
    limit = float(road.speed_limit)
    return Route(
        stamp=stamp,
        seq=seq,
        route_id=road.name,
        waypoints=tuple(
            Waypoint(x=float(x), y=float(y), s=float(s), width=float(w), speed_limit=limit)
            for (x, y, s), w in zip(wps, width, strict=True)
        ),
    )
