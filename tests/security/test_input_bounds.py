"""Inputs that are valid messages but implausible or oversized, while the real daemon drives the
simulated vehicle (loopback Zenoh, a python-can virtual bus, the simulated ECUs): odometry
stamped an hour ahead, camera and route payloads over their caps, a route of many waypoints.
For each: counted by reason on the status, the daemon keeps driving on the real inputs, the
commands on the wire stay within the envelope and the CAN commands keep their cycle, and what the
daemon holds grows by less than a bound (tests/security/heap.py). And a wedged network, whose
frames keep arriving while its output ages: the vision's own age stops the car."""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.can.safety import EngagementState
from bridge.sim.demo import demo_settings
from bridge.sim.vehicle import route_message
from bridge.wire.codec import encode
from bridge.wire.messages import CameraFrame, Route, Waypoint
from perception.frames import encode_jpeg
from tests.bridge.daemon.harness import TEST_OVERRIDES, Drive, check_envelope, drive, random_lvd_policy
from tests.security.heap import bounded_growth
from tests.security.hostile import FaultyPolicy, at_standstill
from vehicle.sim.routes import params_for, road

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime]

CONTROL_HZ = 50
MAX_TICK_GAP_S = 0.020  # s, the CAN command cycle (10 ms) may stretch at most to this
OVERSIZED_FRAMES = 10
ROUTE_SWAPS = 3
UNDECODABLE_FRAMES = 60  # 3 s at 20 Hz, of ~100 KB each


def _counter(d: Drive, name: str) -> int:
    return int(d.daemon.status().counters.get(name, 0))


def _largest_gap(d: Drive, since: float, until: float = float("inf")) -> float:
    times = [c.time for c in d.tap.steering if since <= c.time <= until]
    assert len(times) > 10
    return max(b - a for a, b in itertools.pairwise(times))


async def _engaged(d: Drive) -> float:
    """Engaged and moving; then the CAN cycle's largest gap over a quiet second, s (the bound on a
    loaded machine: a test sharing two cores with others sees 20-30 ms gaps without any input)."""
    await d.wait_engaged()
    await d.wait_for(lambda: d.sim.ecu_service.powertrain.speed > 1.0, 30, "the car moving")
    start = time.monotonic()
    await asyncio.sleep(1.0)
    return _largest_gap(d, start)


def _check_cycle(d: Drive, span: tuple[float, float], quiet_gap: float) -> None:
    """The CAN cycle during the hostile input (`span`, time.monotonic()): under 20 ms, or under twice
    a quiet second's worst on a loaded machine (a GIL held by a big decode shows as 100s of ms)."""
    assert _largest_gap(d, *span) < max(MAX_TICK_GAP_S, 2.0 * quiet_gap)


async def test_odometry_stamped_an_hour_ahead_is_refused_and_the_real_stream_goes_on(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        quiet = await _engaged(d)
        good = d.daemon.inputs.odometry
        session = d.sim.session
        assert good is not None and session is not None
        async with bounded_growth(d.daemon, "odometry stamped an hour ahead") as growth:
            future = good.model_copy(update={"stamp": good.stamp + 3600.0, "seq": good.seq + 1})
            for _ in range(3):  # fewer than the re-base run: a forger, not a publisher's new clock
                session.put(f"lvd/{d.daemon.settings.vehicle}/odometry", encode(future))
                await asyncio.sleep(0.05)
            await d.wait_for(
                lambda: _counter(d, "odometry.invalid.wire.stamp_ahead") >= 3, 5, "the future odometry counted"
            )
        before = d.daemon.inputs.odometry
        assert before is not None and before.stamp < good.stamp + 60.0
        await d.wait_for(
            lambda: (o := d.daemon.inputs.odometry) is not None and o.stamp > before.stamp + 0.5, 5, "real odometry"
        )
        assert d.daemon.bridge.state is EngagementState.ENGAGED  # one forged sample is no fault
        check_envelope(d.tap, d.params)
        _check_cycle(d, growth.body, quiet)


async def test_payloads_over_their_caps_are_dropped_unread_and_counted(tmp_path: Path) -> None:
    # a route of 1e5 waypoints (6 MB): decoding it held the GIL for over a second. Encoded before
    # the drive: it takes that long here too, in the daemon's process
    big = Route(
        stamp=time.time(),
        seq=10**6,
        route_id="huge",
        waypoints=tuple(Waypoint(x=0.1 * i, y=0.0, s=0.1 * i) for i in range(100_000)),
    )
    payload = encode(big)
    # the camera's cap lowered to 256 KiB (a frame here is ~30 KB): a 16 MiB put takes seconds to cross
    async with drive(tmp_path, overrides=("health.max_camera_bytes=262144",)) as d:
        quiet = await _engaged(d)
        session = d.sim.session
        assert session is not None
        key = f"lvd/{d.daemon.settings.vehicle}"
        h = d.daemon.settings.health
        # puts off the loop: a big put blocks its caller while Zenoh sends it (here the simulator's
        # loop, whose ECUs would miss their heartbeats)
        oversized = b"LV" + b"\x00" * (h.max_camera_bytes + 1)
        what = f"{OVERSIZED_FRAMES} camera frames over the cap, an odometry and a route over theirs"
        async with bounded_growth(d.daemon, what) as growth:
            for _ in range(OVERSIZED_FRAMES):  # one kept would be 256 KiB: a few are over the bound
                await asyncio.to_thread(session.put, f"{key}/camera/front", oversized)
            await asyncio.to_thread(session.put, f"{key}/odometry", b"LV" + b"\x00" * (h.max_odometry_bytes + 1))
            assert len(payload) > h.max_route_bytes
            await asyncio.to_thread(session.put, f"{key}/route", payload)
            for name in ("camera", "odometry", "route"):
                await d.wait_for(lambda n=name: _counter(d, f"{n}.invalid.wire.too_large") >= 1, 5, f"the {name} cap")
            await d.wait_for(
                lambda: _counter(d, "camera.invalid.wire.too_large") == OVERSIZED_FRAMES, 5, "every frame counted"
            )
            await asyncio.sleep(0.5)  # driving on
        assert d.daemon.bridge.state is EngagementState.ENGAGED
        check_envelope(d.tap, d.params)
        _check_cycle(d, growth.body, quiet)


async def test_a_long_route_under_the_cap_is_taken_off_the_loop_without_stalling_the_can_cycle(
    tmp_path: Path,
) -> None:
    async with drive(tmp_path) as d:
        quiet = await _engaged(d)
        session = d.sim.session
        assert session is not None
        # the driven route itself, densified to ~1500 waypoints (under the 256 KiB cap): a route swap
        # to the same geometry, built on the Zenoh thread and swapped in on the loop
        rd = road("straight")
        base = route_message(rd, d.params, time.time(), 10**6)
        steps = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
        between = [
            Waypoint(
                x=a.x + f * (b.x - a.x),
                y=a.y + f * (b.y - a.y),
                s=a.s + f * (b.s - a.s),
                width=a.width,
                speed_limit=a.speed_limit,
            )
            for a, b in itertools.pairwise(base.waypoints)
            for f in steps
        ]
        dense = Route(
            stamp=base.stamp, seq=base.seq, route_id="straight-dense", waypoints=(*between, base.waypoints[-1])
        )
        payload = encode(dense)
        assert len(dense.waypoints) > 1000 and len(payload) < d.daemon.settings.health.max_route_bytes
        d.sim.publish_route = False  # the simulator's own route would swap it back
        key = f"lvd/{d.daemon.settings.vehicle}/route"
        since = time.monotonic()
        await asyncio.to_thread(session.put, key, payload)
        await _swapped_to(d, "straight-dense")
        await asyncio.sleep(1.0)
        # the daemon now holds the long route (~1.3 MB of objects); swapped again and again, it
        # holds one: an old route kept per swap would be MiBs
        _check_cycle(d, (since, time.monotonic()), quiet)
        async with bounded_growth(d.daemon, f"{ROUTE_SWAPS} more swaps of the long route") as growth:
            for i in range(ROUTE_SWAPS):
                moved = tuple(w.model_copy(update={"y": w.y + 1e-3 * (i + 1)}) for w in dense.waypoints)  # 1 mm
                fresh = {"stamp": time.time(), "seq": dense.seq + 1 + i, "route_id": f"straight-dense-{i}"}
                again = dense.model_copy(update={**fresh, "waypoints": moved})
                await asyncio.to_thread(session.put, key, encode(again))
                await _swapped_to(d, f"straight-dense-{i}")
                await asyncio.sleep(0.5)  # (back to back they starve the simulator on two cores)
        assert d.daemon.bridge.state is EngagementState.ENGAGED, d.daemon.reasons
        check_envelope(d.tap, d.params)
        _check_cycle(d, growth.body, quiet)


async def _swapped_to(d: Drive, route_id: str) -> None:
    await d.wait_for(lambda: (r := d.daemon.inputs.latest()[1]) is not None and r.route_id == route_id, 5, route_id)


async def test_a_wedged_network_stops_the_car_while_frames_still_arrive(tmp_path: Path) -> None:
    """The network stops returning (a wedged perception) while the camera keeps sending and the
    control steps keep running on the last vision output: the car stops."""
    params = params_for("straight")
    mpc = demo_settings("lvd-nmpc", "straight", "tcp/127.0.0.1:1", "unused", tmp_path, TEST_OVERRIDES).mpc
    policy = FaultyPolicy(random_lvd_policy(params, mpc))
    try:
        async with drive(tmp_path, policy=policy) as d:  # type: ignore[arg-type]
            await _engaged(d)
            async with bounded_growth(d.daemon, "a wedged network"):
                policy.hang_perception = True
                await d.wait_stopping(timeout=3)
                # the camera's health counts the frames the perception thread takes: a wedged one stales it
                assert any(r.startswith(("camera: stale", "vision: stale")) for r in d.daemon.reasons), d.daemon.reasons
                policy.release()
                await d.wait_for(lambda: at_standstill(d), 8, "the standstill")
            check_envelope(d.tap, d.params)
    finally:
        policy.release()


def _undecodable_jpeg() -> bytes:
    """A real 640 x 360 JPEG whose scan names a component the frame does not have: its header (the
    size the daemon checks before decoding) is right, the decoder gives up on it."""
    noise = np.random.default_rng(0).integers(0, 256, (360, 640, 3), dtype=np.uint8)  # ~100 KB: a big frame
    jpeg = bytearray(encode_jpeg(noise))
    sos = jpeg.index(b"\xff\xda")
    jpeg[sos + 5] = 0x77  # the first scan component's id
    return bytes(jpeg)


async def test_frames_that_arrive_but_never_decode_stop_the_car_on_the_vision_age(tmp_path: Path) -> None:
    """The camera node goes on sending frames whose JPEG header is valid but whose data does not
    decode: the perception thread takes every frame (the camera's health is fine), the vision
    output freezes at its last value; its age is what stops the car."""
    data = _undecodable_jpeg()
    async with drive(tmp_path) as d:
        await _engaged(d)
        session = d.sim.session
        assert session is not None
        d.sim.publish_camera = False
        key = f"lvd/{d.daemon.settings.vehicle}/camera/front"
        sub = d.daemon.status_report.camera_sub
        assert sub is not None and sub.checker.last_stamp is not None
        t0 = sub.checker.last_stamp  # the simulator's clock
        async with bounded_growth(d.daemon, f"{UNDECODABLE_FRAMES} frames that never decode"):
            for i in range(UNDECODABLE_FRAMES):  # on after the stop: the camera stays alive
                frame = CameraFrame(stamp=t0 + 0.05 * (i + 1), seq=10**6 + i, width=640, height=360, data=data)
                session.put(key, encode(frame))
                await asyncio.sleep(0.05)
            await d.wait_stopping(timeout=0.1)  # stopped while they arrived (its bound: 3 s)
            assert any(r.startswith("vision: stale") for r in d.daemon.reasons), d.daemon.reasons
            assert d.daemon.status().inputs["camera"].alive  # the camera itself did not go quiet
            assert _counter(d, "camera.undecodable") > 0
        check_envelope(d.tap, d.params)


async def test_teleports_and_reverse_odometry_are_refused_and_the_car_drives_on(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        quiet = await _engaged(d)
        session = d.sim.session
        key = f"lvd/{d.daemon.settings.vehicle}/odometry"
        assert session is not None
        async with bounded_growth(d.daemon, "teleporting and reversing odometry") as growth:
            for k in range(6):  # each just after the newest real sample (an older stamp goes "backwards")
                good = d.daemon.inputs.odometry
                assert good is not None
                change = {"x": good.x + 500.0} if k % 2 == 0 else {"speed": -8.0}
                session.put(
                    key, encode(good.model_copy(update={"stamp": good.stamp + 5e-4, "seq": good.seq, **change}))
                )
                await asyncio.sleep(0.1)
            await d.wait_for(lambda: _counter(d, "odometry.invalid.teleport") >= 1, 5, "the teleports counted")
            await d.wait_for(lambda: _counter(d, "odometry.invalid.reverse") >= 1, 5, "the reverse speeds counted")
        odo = d.daemon.inputs.odometry
        assert odo is not None and odo.speed >= 0.0 and abs(odo.x - good.x) < 50.0
        assert d.daemon.bridge.state is EngagementState.ENGAGED
        check_envelope(d.tap, d.params)
        _check_cycle(d, growth.body, quiet)
