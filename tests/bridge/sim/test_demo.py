"""`lvd demo`: the simulator and the daemon over loopback Zenoh and virtual CAN reach the goal of
a route with obstacles; the log holds every channel of the log format
with increasing sequence numbers."""

from __future__ import annotations

import collections
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from bridge.record.log_format import RAW_IMAGE_TOPIC, SCENE_CANDIDATES_TOPIC, SCENE_DETECTED_TOPIC, static_channels
from bridge.sim.demo import DEFAULT_POLICY, DEFAULT_ROUTE, DEFAULT_SEED, MAX_REENGAGEMENTS, run_demo
from replay.log.reader import read_log
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import Outcome, make_world

pytestmark = [pytest.mark.timeout(240), pytest.mark.realtime]

DEMO_ROUTE = DEFAULT_ROUTE
DEMO_SEED = DEFAULT_SEED


async def test_demo_reaches_the_goal_around_obstacles(tmp_path: Path) -> None:
    world = make_world(road(DEMO_ROUTE), params_for(DEMO_ROUTE), DEMO_SEED)
    assert world.static or world.dynamic, "the demo route must have obstacles to go round"
    result = await run_demo(route=DEMO_ROUTE, policy=DEFAULT_POLICY, seed=DEMO_SEED, out=tmp_path, duration=90.0)
    assert result.outcome is Outcome.GOAL, (result.outcome, result.distance_m, result.stops, result.counters)
    assert not result.crashed
    # a starved moment of a loaded machine may stop the car (an input stale, the ECUs' command
    # timeout); the demo's operator engages again, and the drive still reaches the goal
    assert len(result.stops) <= MAX_REENGAGEMENTS, result.stops
    assert all(any(k in r for k in ("stale", "rate", "TIMEOUT")) for r in result.stops), result.stops
    # at a useful pace: LVD-NMPC holds its speed to what it can stop within the 35 m its candidates
    # trust the camera and slows round the obstacles
    assert result.avg_speed > 0.2 * params_for(DEMO_ROUTE).max_speed, result.avg_speed
    assert result.log_dir is not None

    counts: collections.Counter[str] = collections.Counter()
    last_seq: dict[str, int] = {}
    for record in read_log(result.log_dir):
        counts[record.topic] += 1
        prev = last_seq.get(record.topic)
        assert prev is None or record.sequence > prev, (record.topic, prev, record.sequence)
        last_seq[record.topic] = record.sequence
    # raw images only for rgb8 cameras; candidate trajectories only from LVD-NMPC, detected
    # obstacles only from a policy with a detector (DWA-NMPC)
    lvd = DEFAULT_POLICY == "lvd-nmpc"
    expected = (
        set(static_channels()) - {RAW_IMAGE_TOPIC} - ({SCENE_DETECTED_TOPIC} if lvd else {SCENE_CANDIDATES_TOPIC})
    )
    expected |= {"/perception", "/mpc/solver", "/latency"}
    missing = {t for t in expected if counts[t] == 0}
    assert not missing, f"channels without messages: {sorted(missing)}"
    assert counts["/can/tx"] > 100 and counts["/can/rx"] > 100


async def test_demo_drives_with_the_shipped_lvd_network(tmp_path: Path) -> None:
    """LVD-NMPC with the shipped weights: the daemon loads them (hash checked), engages and follows
    the road up to the first obstacle."""
    result = await run_demo(route=DEMO_ROUTE, policy="lvd-nmpc", seed=DEMO_SEED, out=tmp_path, duration=8.0)
    assert result.counters.get("engaged", 0) == 1
    assert result.counters.get("gc.collections.gen0", 0) > 0  # the collector's pauses are reported
    assert result.distance_m > 30.0, result
    assert result.outcome is Outcome.TIMEOUT  # still driving after 8 s: no crash before the first obstacle
    # it follows the road: near the centreline all the way (e_xy, paired by time with the faster
    # expert, measures the lag too, so it is only required to be defined)
    traj = result.trajectory
    lateral = road(DEMO_ROUTE).project(traj[:, 1], traj[:, 2]).lateral
    assert float(np.max(np.abs(lateral))) < 1.0, float(np.max(np.abs(lateral)))
    assert result.e_xy is not None and math.isfinite(result.e_xy)
    # each fresh vision output's command goes out once, newest last: the vision-triggered step (in
    # the perception thread) and the periodic one (in the control thread) never send an older one
    assert result.log_dir is not None
    fresh, sent, seen = [], [], []
    for record in read_log(result.log_dir):
        if record.topic == "/perception" and record.value["fresh"]:
            fresh.append(record.value["frame_stamp"])
            seen.append(record.value["obstacles_stamp"])
        elif record.topic == "/latency":
            sent.append(record.value["frame_stamp"])
    assert len(fresh) > 40
    # the detector check (on by default) reads each frame's obstacles a frame behind the network:
    # a fresh output's are those of the fresh frame before it (none yet at the first, or after a reset)
    assert all(s is None or s == f for s, f in zip(seen[1:], fresh, strict=False)), (seen, fresh)
    assert sum(s is not None for s in seen) >= len(seen) - 2
    assert all(a < b for a, b in itertools.pairwise(sent)), "a command from an older vision output"
    # (a command can leave just before the shutdown logs its frame's perception record)
    assert {s for s in sent if s <= fresh[-1]} <= set(fresh)
    assert len(sent) >= 0.9 * len(fresh)
