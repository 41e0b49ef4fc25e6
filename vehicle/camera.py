"""The front camera's geometry: intrinsics, mounting, and the projections between the map, the
vehicle, the camera and the pixels. No rendering (vehicle.sim.render draws the simulated frames).

Frames: vehicle frame X forward, Y left, Z up, origin on the ground under the centre of mass.
The camera sits `mount.forward` ahead of the centre of mass at `mount.height`, pitched down by
`mount.pitch`; camera axes x right, y down, z along the optical axis. Pixel (u, v) =
(fx x / z + cx, fy y / z + cy). The horizon is the row cy - fy tan(pitch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]
PASSENGER_CAR_LENGTH = 4.77  # m: the mount below is scaled from the passenger car's
# m on the passenger car: the camera obstacle detector's reliable range (every 10-15 m range bin up
# to 60 m at recall >= 0.8: perception/train/detector_eval.py, docs/benchmarks.md)
SIGHT_RANGE = 60.0


def sight_range(params: VehicleParams) -> float:
    """m: how far the camera is trusted to show an obstacle, scaled with the vehicle's length."""
    return SIGHT_RANGE * params.length / PASSENGER_CAR_LENGTH


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 360

    @classmethod
    def from_fov(cls, width: int = 640, height: int = 360, hfov_deg: float = 80.0) -> Intrinsics:
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, 0.5 * width, 0.5 * height, width, height)


@dataclass(frozen=True)
class Mount:
    height: float  # m above the ground
    pitch: float  # rad, positive looks down
    forward: float = 0.0  # m ahead of the centre of mass

    @classmethod
    def for_vehicle(cls, params: VehicleParams) -> Mount:
        """A windscreen camera scaled to the vehicle: passenger car 1.3 m high; model car 0.15 m."""
        scale = params.length / PASSENGER_CAR_LENGTH
        return cls(height=max(0.12, 1.3 * scale), pitch=0.06 if scale > 0.5 else 0.12, forward=0.3 * params.length)


@dataclass
class CameraGeometry:
    """Where a pixel looks and where a point appears, for one camera on one vehicle."""

    intrinsics: Intrinsics
    mount: Mount

    def __post_init__(self) -> None:
        c, s = math.cos(self.mount.pitch), math.sin(self.mount.pitch)
        # Rows: camera x, y, z axes in the vehicle frame.
        self._rot = np.array([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]])

    @classmethod
    def for_vehicle(cls, params: VehicleParams, intrinsics: Intrinsics | None = None) -> CameraGeometry:
        return cls(intrinsics or Intrinsics.from_fov(), Mount.for_vehicle(params))

    @property
    def axes(self) -> FloatArray:
        """[3, 3] rows: the camera's x, y, z axes in the vehicle frame (the mount's rotation)."""
        return self._rot.copy()

    @property
    def horizon_row(self) -> float:
        k = self.intrinsics
        return k.cy - k.fy * math.tan(self.mount.pitch)

    def vehicle_to_camera(self, points: FloatArray) -> FloatArray:
        """[..., 3] vehicle-frame points -> camera frame."""
        p = np.asarray(points, dtype=float) - np.array([self.mount.forward, 0.0, self.mount.height])
        out: FloatArray = p @ self._rot.T
        return out

    def world_to_vehicle(self, points: FloatArray, pose: tuple[float, float, float]) -> FloatArray:
        """[..., 3] (or [..., 2] on the ground) map-frame points -> vehicle frame of `pose`."""
        pts = np.asarray(points, dtype=float)
        x, y, rho = pose
        c, s = math.cos(rho), math.sin(rho)
        dx, dy = pts[..., 0] - x, pts[..., 1] - y
        z = pts[..., 2] if pts.shape[-1] > 2 else np.zeros_like(dx)
        return np.stack((c * dx + s * dy, -s * dx + c * dy, z), axis=-1)

    def camera_to_pixel(self, cam: FloatArray) -> FloatArray:
        k = self.intrinsics
        z = cam[..., 2]
        return np.stack((k.fx * cam[..., 0] / z + k.cx, k.fy * cam[..., 1] / z + k.cy), axis=-1)

    def project(
        self, points: FloatArray, pose: tuple[float, float, float] | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Pixels [..., 2] and depths [...] (camera z) of points: map frame if `pose` is given,
        else vehicle frame. Points behind the camera get depth <= 0 (their pixels are meaningless)."""
        pts = np.asarray(points, dtype=float)
        veh = self.world_to_vehicle(pts, pose) if pose is not None else pts
        cam = self.vehicle_to_camera(veh)
        return self.camera_to_pixel(cam), cam[..., 2]

    def visible_distance(
        self,
        points_xy: FloatArray,
        arc: FloatArray,
        pose: tuple[float, float, float],
        sight: float,
        seen_anyway: NDArray[np.bool_] | None = None,
    ) -> float:
        """m along a path ahead that the camera at `pose` shows: `points_xy` [M, 2] (map frame) at
        arc lengths `arc` [M] (m, increasing, spaced evenly) from where the distance counts; the
        distance to the sample before the first one behind the camera, outside the horizontal field
        of view or beyond `sight` m (`seen_anyway`: samples that count as seen regardless, e.g. past
        the road's end). The whole path seen: its length."""
        veh = self.world_to_vehicle(np.asarray(points_xy, dtype=float), pose)
        dx = veh[:, 0] - self.mount.forward
        half_fov = math.atan(0.5 * self.intrinsics.width / self.intrinsics.fx)
        seen = (dx > 0) & (np.abs(np.arctan2(veh[:, 1], dx)) <= half_fov) & (np.hypot(dx, veh[:, 1]) <= sight)
        if seen_anyway is not None:
            seen |= seen_anyway
        if bool(np.all(seen)):
            return float(arc[-1] - arc[0])
        first = int(np.argmin(seen))  # the first unseen sample
        step = float(arc[1] - arc[0]) if len(arc) > 1 else 0.0
        return max(0.0, float(arc[first] - arc[0]) - step)

    def ground_rays(self) -> FloatArray:
        """[H, W, 2] vehicle-frame ground point (X, Y) seen by each pixel; NaN above the horizon."""
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(k.width) + 0.5, np.arange(k.height) + 0.5)
        ray_cam = np.stack(((u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)), axis=-1)
        ray = ray_cam @ self._rot  # camera -> vehicle (rotation transpose)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ray[..., 2] < -1e-9, -self.mount.height / ray[..., 2], np.nan)
        gx = self.mount.forward + t * ray[..., 0]
        gy = t * ray[..., 1]
        out: FloatArray = np.stack((gx, gy), axis=-1)
        return out
