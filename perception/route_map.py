"""The route's offset map: an input channel telling the LVD network where each lateral offset of
the route runs in the frame (weights whose config sets `route_map`).

The candidates are offsets from the route (`perception.candidates`), but the frame shows only the
road: at the start of a tight bend the road beyond it runs behind an obstacle at the bend, and
the network trained without this channel read which side of the route such a box is on
mirrored (docs/training/report.md). The map draws, on the flat ground the camera sees, the strip
of every lateral offset d within OFFSET_REACH m of the route from the car to MAP_AHEAD m ahead,
each as the grey level 128 + d * LEVELS_PER_M (left positive); the rest of the frame is 0. Strips
are drawn at the camera's resolution, the far ranges first so that nearer ground covers them where
the route bends back, then laid out like the colour frame (`frames.network_frame`): the base of an
obstacle sits on the level of its offset. The live path draws it from the pose and the route it
has per frame; the dataset draws it from each frame's pose, so the shards stay as they are.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.frames import INPUT_HEIGHT, INPUT_WIDTH, Fovea, network_layout
from perception.route_line import frenet_to_world, polyline, project
from vehicle.camera import CameraGeometry, Intrinsics

U8 = NDArray[np.uint8]

OFFSET_REACH = 3.5  # m each side of the route: the candidates' +-2.5 m and a car's half-width beyond
STRIP = 0.25  # m: the candidates' offsets are 0.25 m apart
LEVELS_PER_M = 32.0  # grey levels per m of offset: +-3.5 m is 16 .. 240, off the map 0
MAP_AHEAD = 60.0  # m along the route: the camera's sight (vehicle.camera.SIGHT_RANGE)
STEP = 1.0  # m between the route samples of the strips' edges
RANGES = 2  # the strips are drawn in this many ranges of distance, far first (a bend folding back)
# the map is drawn at this fraction of the camera's resolution: the far band of the fovea keeps every
# other column of the frame (frames.Fovea), so half size loses no column; 0.5 vs 0.7 ms a frame
DRAW_SCALE = 0.5
MIN_DEPTH = 0.5  # m: route samples nearer the camera plane than this end the map (a bend behind it)


def offset_levels() -> tuple[NDArray[np.float64], U8]:
    """(edges [S + 1] m, grey levels [S]) of the strips."""
    edges = np.arange(-OFFSET_REACH, OFFSET_REACH + 1e-9, STRIP)
    mids = 0.5 * (edges[:-1] + edges[1:])
    return edges, np.round(128.0 + LEVELS_PER_M * mids).astype(np.uint8)


_EDGES, _LEVELS = offset_levels()


def draw_offset_map(geometry: CameraGeometry, route_xy: ArrayLike, pose: tuple[float, float, float]) -> U8:
    """uint8 [H, W] at the camera's resolution: the strips' grey levels where the flat ground shows
    them from `pose` (map frame x, y m, heading rad), 0 elsewhere."""
    k = geometry.intrinsics
    out = np.zeros((k.height, k.width), np.uint8)
    line = polyline(route_xy)
    s = project(line, pose[0], pose[1]) + np.arange(0.0, MAP_AHEAD + 1e-9, STEP)
    centre = frenet_to_world(line, s, 0.0)  # [n, 3] x, y, heading
    normal = np.stack((-np.sin(centre[:, 2]), np.cos(centre[:, 2])), axis=-1)  # left
    world = centre[:, None, :2] + _EDGES[None, :, None] * normal[:, None, :]  # [n, S + 1, 2]
    px, depth = geometry.project(world, pose)
    near = np.all(depth >= MIN_DEPTH, axis=1)
    first_far = int(np.argmax(near))  # the route at the car is behind the camera's plane: start ahead of it
    behind = np.nonzero(~near[first_far:])[0]
    end = first_far + (int(behind[0]) if len(behind) else len(s) - first_far)
    if end - first_far < 2:
        return out
    pts = np.round(px[first_far:end] * 8.0).astype(np.int32)  # 3 fractional bits (cv2's shift)
    bounds = np.linspace(0, len(pts) - 1, RANGES + 1).round().astype(int)
    for a, b in zip(bounds[-2::-1], bounds[:0:-1], strict=True):  # far ranges first
        # [S, 2 (b - a + 1), 2]: each strip's polygon, out along its right edge and back along its left
        polys = np.ascontiguousarray(np.concatenate((pts[a : b + 1, :-1], pts[a : b + 1, 1:][::-1])).swapaxes(0, 1))
        for poly, level in zip(polys, _LEVELS, strict=True):
            cv2.fillPoly(out, [poly], int(level), lineType=cv2.LINE_8, shift=3)
    return out


def drawing_geometry(geometry: CameraGeometry) -> CameraGeometry:
    """The camera at DRAW_SCALE of its resolution (the same rays)."""
    k = geometry.intrinsics
    r = DRAW_SCALE
    small = Intrinsics(k.fx * r, k.fy * r, k.cx * r, k.cy * r, round(k.width * r), round(k.height * r))
    return CameraGeometry(small, geometry.mount)


def offset_map(
    camera: CameraGeometry,
    route_xy: ArrayLike,
    pose: tuple[float, float, float],
    fovea: Fovea | None,
    width: int = INPUT_WIDTH,
    height: int = INPUT_HEIGHT,
) -> U8:
    """uint8 [height, width]: the offset map in the network input's layout (the colour frame's),
    drawn by `camera`, the camera at its drawing scale (`drawing_geometry`, made once)."""
    return network_layout(draw_offset_map(camera, route_xy, pose), width, height, fovea)


def offset_maps(
    geometry: CameraGeometry,
    route_xy: ArrayLike,
    poses: ArrayLike,
    fovea: Fovea | None,
    width: int = INPUT_WIDTH,
    height: int = INPUT_HEIGHT,
) -> U8:
    """uint8 [N, height, width]: the map of each of `poses` [N, >= 3] (x, y, heading) seen by the
    camera `geometry` (at its own resolution)."""
    p = np.asarray(poses, dtype=float)
    camera = drawing_geometry(geometry)
    out = np.empty((len(p), height, width), np.uint8)
    for i, (x, y, h) in enumerate(p[:, :3]):
        out[i] = offset_map(camera, route_xy, (float(x), float(y), float(h)), fovea, width, height)
    return out
