"""The route's offset map: the LVD network's fourth input channel (perception.route_map)."""

from __future__ import annotations

import numpy as np
import pytest

from perception.frames import network_layout
from perception.lvd_net import LvdNetConfig
from perception.route_line import frenet, frenet_to_world, polyline
from perception.route_map import (
    LEVELS_PER_M,
    OFFSET_REACH,
    STRIP,
    draw_offset_map,
    drawing_geometry,
    offset_map,
    offset_maps,
)
from perception.train.candidate_scores import route_waypoints
from vehicle.camera import CameraGeometry
from vehicle.sim.routes import params_for, road


def _scene(
    route: str, s_car: float, d_car: float = 0.0
) -> tuple[CameraGeometry, np.ndarray, tuple[float, float, float]]:
    """The full-size camera of the route's vehicle, the route the daemon gets, and a pose `d_car` m
    left of the route at arc length `s_car`, heading along it."""
    params = params_for(route)
    route_xy = route_waypoints(road(route), params)
    x, y, h = frenet_to_world(polyline(route_xy), [s_car], [d_car])[0]
    return CameraGeometry.for_vehicle(params), route_xy, (float(x), float(y), float(h))


def _level(d: float) -> float:
    return 128.0 + LEVELS_PER_M * d


def _ground(cam: CameraGeometry, u: float, v: float) -> tuple[float, float] | None:
    """Vehicle-frame ground point seen at pixel coordinates (u, v): OpenCV's fill, like the
    renderer's, has pixel centres at integer coordinates (`ground_rays` takes them at +0.5)."""
    k, m = cam.intrinsics, cam.mount
    ray = cam.axes.T @ np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
    if ray[2] >= -1e-9:
        return None  # at or above the horizon
    t = -m.height / ray[2]
    return m.forward + t * ray[0], t * ray[1]


@pytest.mark.parametrize(
    ("route", "s_car", "d_car"), [("straight", 20.0, 0.0), ("arc-right-r30", 60.0, -1.0), ("circle", 10.0, 0.5)]
)
def test_each_pixel_shows_the_offset_of_the_ground_it_sees(route: str, s_car: float, d_car: float) -> None:
    """Each drawn pixel against the offset of the ground it sees: within a strip on average and two
    at worst (one row far ahead spans metres of road, across which the strips of a bend slant)."""
    geometry, route_xy, pose = _scene(route, s_car, d_car)
    cam = drawing_geometry(geometry)
    image = draw_offset_map(cam, route_xy, pose)
    assert image.shape == (cam.intrinsics.height, cam.intrinsics.width)
    line = polyline(route_xy)
    x, y, h = pose
    errors = []
    for v in range(0, image.shape[0], 3):
        for u in range(0, image.shape[1], 5):
            g = _ground(cam, u, v)
            if image[v, u] == 0 or g is None or g[0] > 40.0:
                continue
            _, d = frenet(line, x + g[0] * np.cos(h) - g[1] * np.sin(h), y + g[0] * np.sin(h) + g[1] * np.cos(h))
            if abs(d) < OFFSET_REACH - STRIP:  # the outermost strips' pixels straddle the map's end
                errors.append(abs(float(image[v, u]) - _level(d)))
    err = np.array(errors)
    assert len(err) > 300
    assert err.mean() < 0.5 * LEVELS_PER_M * STRIP and np.percentile(err, 99) < 2 * LEVELS_PER_M * STRIP


def test_off_the_route_and_above_the_horizon_the_map_is_zero() -> None:
    geometry, route_xy, pose = _scene("straight", 20.0)
    cam = drawing_geometry(geometry)
    image = draw_offset_map(cam, route_xy, pose)
    assert not image[: int(cam.horizon_row) - 1].any()  # the sky
    px, _ = cam.project(np.array([[pose[0] + 15.0, pose[1] + 6.0]]), pose)  # 6 m left: grass
    assert image[int(px[0, 1]), int(px[0, 0])] == 0
    # straight ahead on the centreline the level is 128, left of it higher, right of it lower
    row = image[int(cam.project(np.array([[pose[0] + 12.0, pose[1]]]), pose)[0][0, 1])]
    centre = cam.intrinsics.width // 2
    assert abs(int(row[centre]) - 128) <= 4 and row[centre - 20] > row[centre] > row[centre + 20] > 0


def test_a_right_bend_runs_right_in_the_far_band() -> None:
    """In the row that sees the ground 25 m straight ahead, the route's centre (level 128) is drawn
    where the route is there: the frame's centre on the straight, well right of it at the start
    of the tight arc."""
    for route in ("straight", "arc-right-r30"):
        geometry, route_xy, pose = _scene(route, 60.0)
        cam = drawing_geometry(geometry)
        image = draw_offset_map(cam, route_xy, pose).astype(int)
        ahead = np.array([[pose[0] + 25.0 * np.cos(pose[2]), pose[1] + 25.0 * np.sin(pose[2])]])
        v = round(cam.project(ahead, pose)[0][0, 1])
        drawn = np.nonzero(image[v])[0]
        centre = int(drawn[np.argmin(np.abs(image[v, drawn] - 128))])
        # where the route crosses that row: its samples ahead projected, the one nearest the row
        line = polyline(route_xy)
        s_car, _ = frenet(line, pose[0], pose[1])
        samples = frenet_to_world(line, s_car + np.arange(5.0, 40.0, 0.05), 0.0)[:, :2]
        px, _ = cam.project(samples, pose)
        u_route = float(px[np.argmin(np.abs(px[:, 1] - v)), 0])
        assert abs(centre - u_route) <= 5, route  # 128 is where two strips meet: a strip or two wide
        middle = cam.intrinsics.width / 2
        assert (u_route > middle + 30) if route != "straight" else abs(u_route - middle) < 1


def test_the_map_has_the_network_inputs_layout() -> None:
    geometry, route_xy, pose = _scene("arc-left-r30", 50.0)
    config = LvdNetConfig.for_vehicle(params_for("arc-left-r30"))
    cam = drawing_geometry(geometry)
    small = offset_map(cam, route_xy, pose, config.fovea)
    assert small.shape == (config.image_height, config.image_width) and small.dtype == np.uint8
    np.testing.assert_array_equal(small, network_layout(draw_offset_map(cam, route_xy, pose), fovea=config.fovea))
    assert small[config.fovea.sky_rows + config.fovea.far_rows :].mean() > 50  # the near road is drawn
    many = offset_maps(geometry, route_xy, np.array([pose, pose]), config.fovea)
    np.testing.assert_array_equal(many, np.stack([small, small]))


def test_a_route_behind_the_camera_draws_nothing() -> None:
    """Turned round on the straight: every route sample ahead is behind the camera, whose pixels
    would be garbage; the map stays empty rather than drawing them."""
    geometry, route_xy, (x, y, h) = _scene("straight", 20.0)
    assert not draw_offset_map(drawing_geometry(geometry), route_xy, (x, y, h + np.pi)).any()
    assert draw_offset_map(drawing_geometry(geometry), route_xy, (x, y, h)).any()
