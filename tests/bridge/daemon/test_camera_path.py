"""The camera path's order: frames go from the Zenoh thread to the perception thread and the loop's
bookkeeping of a frame waits for its control step; the log must still hold the frames' perception
records in frame order, however slow the control step (a re-run replays them in log order)."""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path

import pytest

from control.policies.interface import ControlOutput, PerceptionOutput, RouteView, VehicleState
from control.policies.lvd_nmpc import LvdNmpcPolicy
from replay.log.reader import read_log
from tests.bridge.daemon.harness import check_envelope, drive, random_lvd_policy

pytestmark = [pytest.mark.timeout(180), pytest.mark.realtime]

BUSY_LOOP_S = 0.03  # s the event loop is held up, then free
SLOW_CONTROL_S = 0.07  # s per control step: longer than a 20 Hz camera's frame period


class _SlowControl(LvdNmpcPolicy):
    """LVD-NMPC whose control steps take 70 ms: the next frame is perceived while one still runs."""

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        time.sleep(SLOW_CONTROL_S)
        return super().control(state, route, perception)


async def test_perception_records_stay_in_frame_order_behind_a_slow_control_step(tmp_path: Path) -> None:
    from vehicle.sim.routes import params_for

    params = params_for("straight")
    base = random_lvd_policy(params)
    policy = _SlowControl(
        params, base.perception, base.tracker.settings, frame_period=base.frame_period, input_size=base.input_size
    )
    async with drive(tmp_path, policy=policy) as d:
        await d.wait_for(lambda: d.daemon.counters["perception.skipped_frames"] >= 20, 60, "frames")
        log_dir = d.daemon.log.run_dir if d.daemon.log is not None else None
        check_envelope(d.tap, d.params)
    assert log_dir is not None
    stamps = [float(r.value["frame_stamp"]) for r in read_log(log_dir) if r.topic == "/perception"]
    assert len(stamps) >= 40
    assert all(a < b for a, b in itertools.pairwise(stamps)), "perception records out of frame order"


class _CallOrder(LvdNmpcPolicy):
    """LVD-NMPC that notes the inputs of each control step in the order it ran them."""

    calls: list[tuple[float, float]]

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        self.calls.append((state.stamp, 0.0 if perception is None else perception.frame_stamp))
        return super().control(state, route, perception)


async def test_plans_are_logged_in_the_order_the_policy_ran_them(tmp_path: Path) -> None:
    """The policy keeps state between steps (its last command, its chosen candidate): a re-run
    repeats the log's order, so the log must hold the plans in the order of the calls, though a
    periodic step's result reaches the loop later than a vision step's (it raced ahead before)."""
    from vehicle.sim.routes import params_for

    params = params_for("straight")
    base = random_lvd_policy(params)
    policy = _CallOrder(
        params, base.perception, base.tracker.settings, frame_period=base.frame_period, input_size=base.input_size
    )
    policy.calls = []

    async def busy_loop() -> None:  # a loaded machine: steps finish while the loop is held up
        while True:
            time.sleep(BUSY_LOOP_S)
            await asyncio.sleep(BUSY_LOOP_S)

    async with drive(tmp_path, policy=policy) as d:
        hog = asyncio.create_task(busy_loop())
        await d.wait_for(lambda: d.daemon.counters["control.steps"] >= 250, 60, "control steps")
        hog.cancel()
        log_dir = d.daemon.log.run_dir if d.daemon.log is not None else None
        calls = list(policy.calls)
        assert d.daemon.counters["control.bookkeeping_lost"] == 0
    assert log_dir is not None
    plans = [r.value for r in read_log(log_dir) if r.topic == "/lvd/plan"]
    logged = [(p.state.stamp, p.frame_stamp) for p in plans if p.state is not None]
    assert len(logged) >= 250
    assert logged == calls[: len(logged)], "plans logged out of the order the policy ran them"
    assert [p.seq for p in plans] == list(range(len(plans)))
    assert all(a.stamp <= b.stamp for a, b in itertools.pairwise(plans))
