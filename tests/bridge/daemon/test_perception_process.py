"""The perception stage in a child process gives the same outputs as in this process, reports bad
frames and a dead child clearly, and restarts."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from bridge.daemon.perception_process import BadFrameError, PerceptionProcess, PerceptionProcessError, PerceptionSpec
from control.policies.factory import DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS, build_policy
from control.policies.interface import RouteView, VehicleState
from perception.frames import decode_jpeg, encode_jpeg
from vehicle.sim.render import make_camera
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import make_world

pytestmark = pytest.mark.timeout(180)


def test_child_process_perception_matches_in_process_and_recovers() -> None:
    route_name = "straight"
    params = params_for(route_name)
    rd = road(route_name)
    world = make_world(rd, params, 1_000_001)
    camera = make_camera(params, 1)
    route = RouteView.from_points(route_name, rd.to_waypoints(2.0)[:, :2])
    # an obstacle ahead so that the detector has something to find
    box = world.static[0].box
    s_box = float(rd.project(box.x, box.y).s)
    pose = rd.pose_at(max(0.0, s_box - 25.0))
    state = VehicleState(100.0, float(pose[0]), float(pose[1]), float(pose[2]), 10.0)
    jpeg = encode_jpeg(camera.render_world(world, state.pose, 0.0, 0))

    local = build_policy("dwa-nmpc", params).policy
    expected = local.perceive(decode_jpeg(jpeg), 100.0, state, route)
    assert len(expected.obstacles) >= 1

    spec = PerceptionSpec("dwa-nmpc", params, DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS)
    proc = PerceptionProcess(spec)
    proc.start()
    try:
        assert proc.alive and proc.pid != os.getpid()
        got = proc.perceive(jpeg, "jpeg", 640, 360, 100.0, state, route)
        np.testing.assert_array_equal(got.obstacles, expected.obstacles)
        assert got.frame_stamp == 100.0

        with pytest.raises(BadFrameError):
            proc.perceive(b"\xff\xd8garbage\xff\xd9", "jpeg", 640, 360, 100.1, state, route)
        # still serving after a bad frame
        assert len(proc.perceive(jpeg, "jpeg", 640, 360, 100.2, state, route).obstacles) >= 1

        assert proc.pid is not None
        os.kill(proc.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while proc.alive and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(PerceptionProcessError):
            proc.perceive(jpeg, "jpeg", 640, 360, 100.3, state, route)
        proc.restart()
        assert proc.restarts == 1 and proc.alive
        assert len(proc.perceive(jpeg, "jpeg", 640, 360, 100.4, state, route).obstacles) >= 1
    finally:
        proc.close()
    assert not proc.alive


def test_a_child_that_cannot_load_its_weights_fails_at_start(tmp_path: object) -> None:
    params = params_for("straight")
    spec = PerceptionSpec("lvd-nmpc", params, DEFAULT_LVD_WEIGHTS.with_name("missing.pt"), DEFAULT_PILOTNET_WEIGHTS)
    with pytest.raises(PerceptionProcessError, match=r"missing\.pt"):
        PerceptionProcess(spec).start()


def test_the_child_takes_its_niceness() -> None:
    import psutil

    # raising it is always permitted; lowering it (the default, -10) needs root or CAP_SYS_NICE
    params = params_for("straight")
    want = min(19, os.nice(0) + 3)
    spec = PerceptionSpec("dwa-nmpc", params, DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS, nice=want)
    pp = PerceptionProcess(spec)
    pp.start()
    try:
        assert pp.pid is not None and psutil.Process(pp.pid).nice() == want
    finally:
        pp.close()
    assert os.nice(0) != want  # this process is untouched
