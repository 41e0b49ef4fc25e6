"""The supervisor's engage state machine with the real parts it drives (tests/bridge/daemon/
supervisor_rig.py: the CAN bridge and the simulated ECUs on a python-can virtual bus, the CAN
sender's ticks, the control path's liveness; the engage topic on a real Zenoh session on loopback).

These tests alone hold bridge/daemon/supervisor.py at 100 % line and branch coverage (`make test`):
auto and explicit engage, each refusal, the minimum-risk stop started by a disengage at speed and
by each fault while engaged, the latches and their cause checks at the next engage, the ECU
re-arm (its engage, its cancellation, its refusal), and the engage topic (its results, its
throttled events, a flood, samples before the start and after the loop closed)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest

from bridge.can.safety import ActuatorRequest, EngagementState
from bridge.daemon.health import (
    CAN_LOST,
    CONTROL_HUNG,
    CONTROL_INVALID,
    CONTROL_STALE,
    ECU_FAULT,
    FOREIGN_FRAME,
    LOG_FAILED,
    STEERING_MISMATCH,
)
from bridge.daemon.supervisor import (
    COMMAND_STATUS_MIN_S,
    ECU_ENGAGE_GRACE_S,
    ECU_REARM_TICKS,
    MAX_PENDING_COMMANDS,
    REFUSAL_LOG_S,
)
from bridge.record.log_writer import LogWriter
from bridge.zenoh.session import ZenohSettings, free_loopback_port, open_session
from control.policies.factory import build_policy
from control.policies.interface import DrivingPolicy
from tests.bridge.daemon.supervisor_rig import PARAMS, Rig, rig_settings, supervisor_rig
from tests.operator_keys import OperatorKey
from tests.security.hostile import Intruder
from vehicle.can_db import CONTROLLER_HEARTBEAT, EcuState, FaultCode

pytestmark = [pytest.mark.timeout(60), pytest.mark.realtime]

EVENTS = "bridge.daemon.daemon"  # the logger of the daemon's events (bridge.daemon.core)
STOP_S = 8.0  # s, bound on a minimum-risk stop from 3 m/s


@pytest.fixture(scope="module")
def policy() -> DrivingPolicy:
    """The core's policy (the supervisor never calls it)."""
    return build_policy("dwa-nmpc", PARAMS).policy


@pytest.fixture
def events(caplog: pytest.LogCaptureFixture) -> Callable[[str], list[str]]:
    """The texts of the daemon's events so far that contain a text."""
    caplog.set_level(logging.INFO, logger=EVENTS)
    return lambda text: [r.getMessage() for r in caplog.records if r.name == EVENTS and text in r.getMessage()]


async def _standstill(rig: Rig) -> None:
    await rig.wait_for(
        lambda: (
            rig.state is EngagementState.SAFE_STOP
            and (p := rig.bridge.status.powertrain) is not None
            and abs(p.value) <= 0.05
        ),
        "the standstill",
        STOP_S,
    )


def _reasons_with(rig: Rig, prefix: str) -> list[str]:
    return [r for r in rig.supervisor.reasons if r.startswith(prefix)]


async def test_auto_engage_waits_for_the_ecus_and_the_vision_and_happens_once(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    settings = rig_settings(tmp_path, "engage.mode=auto")
    async with supervisor_rig(settings, policy, start_ecus=False) as rig:
        assert rig.supervisor.engaged_at is None
        await asyncio.sleep(0.1)  # supervised: healthy, but no ECU reports
        assert rig.state is EngagementState.DISENGAGED and rig.supervisor.reasons == []
        now = asyncio.get_running_loop().time()
        assert "SteeringStatus not received" in rig.supervisor.ecu_problems(now, engaged=False)
        rig.vision = False
        await rig.ecus.start()
        await rig.wait_for(rig.ecus_reporting, "the ECUs reporting")
        await rig.wait_for(lambda: rig.supervisor.reasons == ["vision: no output yet"], "the vision reason")
        assert rig.state is EngagementState.DISENGAGED
        rig.auto_engage, rig.vision = False, True  # the supervision task's alone: never an engage
        await asyncio.sleep(0.1)
        rig.supervisor.watch()
        assert rig.state is EngagementState.DISENGAGED and rig.supervisor.reasons == []
        rig.auto_engage = True
        await rig.wait_for(lambda: rig.state is EngagementState.ENGAGED, "the auto engage")
        assert rig.supervisor.engaged_at is not None and rig.core.counters["engaged"] == 1
        assert rig.supervisor.request_engage(False, "test") is True  # at standstill: let go
        await asyncio.sleep(0.2)
        assert rig.state is EngagementState.DISENGAGED  # once only
        assert rig.core.counters["engaged"] == 1


async def test_an_explicit_engage_is_refused_with_every_present_reason_then_taken(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        await asyncio.sleep(0.1)
        assert rig.state is EngagementState.DISENGAGED  # manual: no engage by itself
        rig.vision = False
        rig.control_alive = False  # the control task silent, its request ageing
        for _ in range(rig.liveness.invalid_steps - 1):  # bad outputs, fewer than the fault's
            rig.liveness.on_step(False, "non-finite steer")
        await asyncio.sleep(2 * rig.liveness.timeout_s)
        assert rig.supervisor.request_engage(True, "test") is False
        for prefix in (
            f"{CONTROL_HUNG}: control task silent",
            f"{CONTROL_INVALID}: ",
            f"{CONTROL_STALE}: control request",
        ):
            assert _reasons_with(rig, prefix), (prefix, rig.supervisor.reasons)
        assert "vision: no output yet" in rig.supervisor.reasons
        assert rig.core.counters["engage.refused"] == 1 and rig.state is EngagementState.DISENGAGED
        rig.vision, rig.control_alive = True, True
        rig.liveness.on_step(True)
        await asyncio.sleep(0.1)
        assert rig.supervisor.request_engage(True, "test") is True
        assert rig.supervisor.request_engage(True, "again") is True  # already engaged: not re-seeded
        assert rig.core.counters["engaged"] == 1


async def test_a_disengage_at_speed_runs_the_stop_which_refuses_both_commands(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        await rig.moving()
        assert rig.supervisor.request_engage(False, "operator") is True
        assert rig.state is EngagementState.DEGRADED
        assert rig.supervisor.request_engage(False, "operator") is False  # the stop runs on
        assert rig.core.counters["disengage.refused"] == 1
        assert rig.supervisor.request_engage(True, "operator") is False
        assert _reasons_with(rig, "minimum-risk stop in progress (operator: minimum-risk stop to standstill)")
        await _standstill(rig)
        assert rig.supervisor.request_engage(False, "operator") is True
        assert rig.state is EngagementState.DISENGAGED


async def test_an_ecu_dropping_out_of_active_while_engaged_is_a_fault(tmp_path: Path, policy: DrivingPolicy) -> None:
    """The powertrain ECU reports STANDBY (it let go by itself) after the engage grace."""
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        await rig.wait_for(lambda: rig.ecus.powertrain.state is EcuState.ACTIVE, "the powertrain ACTIVE")
        await asyncio.sleep(2 * ECU_ENGAGE_GRACE_S)
        assert rig.state is EngagementState.ENGAGED  # ACTIVE after the grace: no problem
        rig.ecus.powertrain.state = EcuState.STANDBY
        await rig.wait_for(lambda: rig.state is not EngagementState.ENGAGED, "the stop")
        assert _reasons_with(rig, f"{ECU_FAULT}: PowertrainStatus: ECU not active (STANDBY)"), rig.supervisor.reasons
        await _standstill(rig)
        # reporting again (not judged while not engaged): the engage clears the latch
        assert rig.supervisor.request_engage(True, "test") is True
        assert ECU_FAULT not in rig.core.health.faults


def _safe_state(rig: Rig) -> None:
    """The steering ECU goes to its safe state (as on a command timeout): it reports SAFE_STATE
    until an enable edge (Enable=0 frames, then Enable=1)."""
    rig.ecus.steering.state, rig.ecus.steering.fault = EcuState.SAFE_STATE, FaultCode.TIMEOUT


async def _stopped_by_safe_state(rig: Rig) -> None:
    assert rig.supervisor.request_engage(True, "test")
    await rig.wait_for(lambda: rig.ecus.steering.state is EcuState.ACTIVE, "the steering ACTIVE")
    await asyncio.sleep(2 * ECU_ENGAGE_GRACE_S)
    _safe_state(rig)
    await rig.wait_for(lambda: rig.state is not EngagementState.ENGAGED, "the stop")
    assert _reasons_with(rig, f"{ECU_FAULT}: SteeringStatus: ECU in its safe state (TIMEOUT)")
    await _standstill(rig)


async def test_an_ecu_in_its_safe_state_is_re_armed_then_engaged(
    tmp_path: Path, policy: DrivingPolicy, operator_key: OperatorKey, events: Callable[[str], list[str]]
) -> None:
    """Re-armed by Enable=0 frames, then engaged by the daemon itself; the signed engage that
    started it is `pending`, a second one while it runs refused (one is on its way)."""
    async with (
        supervisor_rig(rig_settings(tmp_path, operator_key.override()), policy) as rig,
        _engage_topic(rig) as put,
    ):
        await _stopped_by_safe_state(rig)
        vehicle = rig.core.settings.vehicle
        put(operator_key.payload(vehicle))
        await rig.wait_for(lambda: len(rig.supervisor.commands) == 1, "the result")
        first = rig.supervisor.commands[-1]
        assert (first.outcome, first.reason) == (
            "pending",
            "re-arming the ECUs in their safe state (Enable=0), then engaging",
        )
        assert rig.state is EngagementState.DISENGAGED
        assert rig.supervisor.request_engage(True, "impatient") is False
        put(operator_key.payload(vehicle))
        await rig.wait_for(lambda: len(rig.supervisor.commands) == 2, "the second result")
        second = rig.supervisor.commands[-1]
        assert (second.outcome, second.reason) == ("pending", "an engage after re-arming the ECUs is on its way")
        await rig.wait_for(lambda: rig.state is EngagementState.ENGAGED, "the engage after the re-arm")
        await rig.wait_for(lambda: rig.ecus.steering.state is EcuState.ACTIVE, "the steering ACTIVE again")
        assert events("ECUs re-armed") and events("re-arming with Enable=0")


async def test_a_disengage_or_the_shutdown_cancels_the_re_arm(tmp_path: Path, policy: DrivingPolicy) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        await _stopped_by_safe_state(rig)
        engaged = rig.core.counters["engaged"]
        delay = (ECU_REARM_TICKS + 2) * rig.bridge.sender.period
        assert rig.supervisor.request_engage(True, "test") is False  # re-arming
        assert rig.supervisor.request_engage(False, "operator") is True  # cancels it
        await asyncio.sleep(3 * delay)
        assert rig.state is EngagementState.DISENGAGED and rig.core.counters["engaged"] == engaged
        # the ECU is re-armed now (Enable=0 went out): the next engage needs none
        _safe_state(rig)
        assert rig.supervisor.request_engage(True, "test") is True
        await rig.wait_for(lambda: rig.ecus.steering.state is EcuState.ACTIVE, "the steering ACTIVE")
        rig.supervisor.close()  # nothing to cancel
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        await _stopped_by_safe_state(rig)
        engaged = rig.core.counters["engaged"]
        assert rig.supervisor.request_engage(True, "test") is False  # re-arming
        rig.supervisor.close()  # the daemon shuts down
        await asyncio.sleep(3 * (ECU_REARM_TICKS + 2) * rig.bridge.sender.period)
        assert rig.state is EngagementState.DISENGAGED and rig.core.counters["engaged"] == engaged


async def test_a_re_arm_without_its_enable_0_ticks_is_refused(
    tmp_path: Path, policy: DrivingPolicy, events: Callable[[str], list[str]]
) -> None:
    """The CAN sender thread has stopped: the re-arm's Enable=0 frames never go out, and the
    engage after it is refused (the ECU is still in its safe state)."""
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        await _stopped_by_safe_state(rig)
        await asyncio.to_thread(rig.bridge.sender.stop)
        assert rig.supervisor.request_engage(True, "test") is False
        refusal = "ECU still in its safe state after re-arming: SteeringStatus (TIMEOUT)"
        await rig.wait_for(lambda: bool(events(refusal)), "the refusal after the re-arm", 1.0)
        assert rig.state is EngagementState.DISENGAGED


async def test_a_lost_can_bus_while_engaged_stops_and_latches_until_it_is_back(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        bus = rig.bridge.link.bus
        assert bus is not None
        bus.shutdown()  # the bus dies under the bridge: sends fail, the link reconnects
        await rig.wait_for(lambda: rig.state is not EngagementState.ENGAGED, "the stop")
        assert _reasons_with(rig, f"{CAN_LOST}: CAN bus lost"), rig.supervisor.reasons
        await rig.wait_for(lambda: rig.bridge.link.counters["reconnects"] >= 1 and rig.ecus_reporting(), "reconnected")
        await _standstill(rig)
        rig.supervisor.request_engage(True, "test")  # the ECUs timed out meanwhile: re-armed first
        await rig.wait_for(lambda: rig.state is EngagementState.ENGAGED, "engaged again")
        assert CAN_LOST not in rig.core.health.faults


async def test_a_hung_control_step_while_engaged_stops_and_blocks_the_engage(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        rig.busy_since.set(time.monotonic())  # a step starts and never returns
        await rig.wait_for(lambda: rig.state is not EngagementState.ENGAGED, "the stop")
        assert _reasons_with(rig, f"{CONTROL_HUNG}: control step running for"), rig.supervisor.reasons
        await _standstill(rig)
        assert rig.supervisor.request_engage(True, "test") is False
        assert _reasons_with(rig, f"{CONTROL_HUNG}: still present: control step running")  # once, latched
        assert not _reasons_with(rig, f"{CONTROL_HUNG}: control step")
        rig.busy_since.set(None)
        assert rig.supervisor.request_engage(True, "test") is True


async def test_a_stale_request_degrades_in_the_sender_and_is_raised(tmp_path: Path, policy: DrivingPolicy) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        rig.control_alive = False  # the control task stops: no new requests
        await rig.wait_for(lambda: CONTROL_STALE in rig.core.health.faults, "the stale request raised")
        assert rig.bridge.sender.counters["stale_request"] >= 1
        assert rig.state is not EngagementState.ENGAGED
        assert rig.core.health.faults[CONTROL_STALE].detail.startswith("control request")


async def test_a_steering_that_does_not_follow_and_a_stale_input_stop_the_car(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        steering = rig.ecus.steering
        steering.params = steering.params.model_copy(update={"max_steer_rate": 1e-9})  # seized
        rig.request = ActuatorRequest(steer_angle=0.1, speed=0.0)
        await rig.wait_for(lambda: STEERING_MISMATCH in rig.core.health.faults, "the steering mismatch", 3.0)
        assert rig.state is not EngagementState.ENGAGED
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        assert rig.supervisor.request_engage(True, "test")
        rig.input_alive = False
        await rig.wait_for(lambda: rig.state is not EngagementState.ENGAGED, "the stop")
        assert _reasons_with(rig, "odometry"), rig.supervisor.reasons
        assert rig.core.counters["degraded"] >= 1


async def test_a_foreign_node_on_our_ids_latches_until_it_is_quiet(tmp_path: Path, policy: DrivingPolicy) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig:
        intruder = Intruder(rig.core.settings.can.channel or "")
        try:
            intruder.send(CONTROLLER_HEARTBEAT, {"State": 1})
            await rig.wait_for(lambda: FOREIGN_FRAME in rig.core.health.faults, "the foreign frame raised")
            assert rig.supervisor.request_engage(True, "test") is False
            assert _reasons_with(rig, f"{FOREIGN_FRAME}: still present")
        finally:
            intruder.close()


async def test_a_failed_log_writer_is_latched_once_when_logging_is_required(
    tmp_path: Path, policy: DrivingPolicy, events: Callable[[str], list[str]]
) -> None:
    """The writer thread fails: its next part cannot be created (the name is taken; a full disk alike)."""
    for required in (True, False):
        settings = rig_settings(tmp_path / str(required), f"log.required={str(required).lower()}")
        async with supervisor_rig(settings, policy) as rig:
            writer = rig.core.log = LogWriter(tmp_path / str(required), "sup", max_part_bytes=4096, chunk_size=1024)
            try:
                (writer.run_dir / "part-0001.mcap").touch()
                for _ in range(100):  # over the first part's size
                    writer.write_event("info", "test", "x" * 100)
                await rig.wait_for(lambda w=writer: w.error is not None, "the writer failed")  # type: ignore[misc]
                await asyncio.sleep(0.1)  # supervised again and again
                if required:
                    assert rig.core.health.faults[LOG_FAILED].count == 1
                    assert len(events("log writer failed, nothing is recorded: FileExistsError")) == 1
                    assert rig.supervisor.request_engage(True, "test") is False
                    assert _reasons_with(rig, f"{LOG_FAILED}: still present: log writer failed")
                else:
                    assert LOG_FAILED not in rig.core.health.faults
                    assert rig.supervisor.request_engage(True, "test") is True
            finally:
                await writer.aclose()


# -- the engage topic ----------------------------------------------------------------------------


@contextlib.asynccontextmanager
async def _engage_topic(rig: Rig) -> AsyncIterator[Callable[[bytes], None]]:
    """A Zenoh session on loopback whose engage-key subscriber is the supervisor's; a `put` on it."""
    key = f"lvd/{rig.core.settings.vehicle}/engage"
    with open_session(ZenohSettings(listen=[f"tcp/127.0.0.1:{free_loopback_port()}"])) as session:
        sub = session.declare_subscriber(key, rig.supervisor.on_engage_sample)
        try:
            yield lambda payload: session.put(key, payload)
        finally:
            sub.undeclare()


async def test_engage_topic_results_and_throttled_events(
    tmp_path: Path, policy: DrivingPolicy, operator_key: OperatorKey, events: Callable[[str], list[str]]
) -> None:
    async with (
        supervisor_rig(rig_settings(tmp_path, operator_key.override()), policy) as rig,
        _engage_topic(rig) as put,
    ):
        pushed: list[float] = []
        rig.supervisor.on_command = lambda: pushed.append(time.monotonic())
        commands = rig.supervisor.commands
        put(b"engage")
        put(b"engage")
        await rig.wait_for(lambda: len(commands) == 2, "two results")
        assert [(c.outcome, c.reason.partition(":")[0]) for c in commands] == [("refused", "unsigned")] * 2
        assert rig.core.counters["engage.refused.unsigned"] == 2
        if commands[1].stamp - commands[0].stamp < COMMAND_STATUS_MIN_S:
            assert len(pushed) == 1  # the second waits for the periodic status
        assert len(events("command refused (unsigned")) == 1  # one event per reason and second
        await asyncio.sleep(REFUSAL_LOG_S)
        put(b"engage")
        await rig.wait_for(lambda: len(events("command refused (unsigned")) == 2, "the next event")
        assert events("(1 more refused for this reason since the last report)")
        vehicle = rig.core.settings.vehicle
        rig.vision = False
        put(operator_key.payload(vehicle))
        await rig.wait_for(lambda: len(commands) == 4, "the refused engage")
        assert (commands[-1].outcome, commands[-1].reason) == ("refused", "vision: no output yet")
        assert commands[-1].key_id == operator_key.key_id and commands[-1].command == "engage"
        rig.vision = True
        put(operator_key.payload(vehicle))
        await rig.wait_for(lambda: len(commands) == 5, "the engage")
        assert (commands[-1].outcome, commands[-1].reason) == ("accepted", "engaged")
        assert rig.state is EngagementState.ENGAGED
        put(operator_key.payload(vehicle, "disengage"))
        await rig.wait_for(lambda: len(commands) == 6, "the disengage")
        assert (commands[-1].outcome, commands[-1].reason) == ("accepted", "disengaged")
        assert rig.state is EngagementState.DISENGAGED


async def test_a_flood_on_the_engage_topic_is_dropped_beyond_the_pending_cap(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    flood = 50
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig, _engage_topic(rig) as put:
        pushed: list[float] = []
        rig.supervisor.on_command = lambda: pushed.append(time.monotonic())
        sender = threading.Thread(target=lambda: [put(b"engage") for _ in range(flood)])
        sender.start()
        sender.join()  # on the loop's thread: the loop runs nothing meanwhile
        time.sleep(0.2)  # the samples in flight delivered
        assert rig.supervisor.commands_dropped == flood - MAX_PENDING_COMMANDS
        await rig.wait_for(lambda: rig.core.counters["engage.refused.unsigned"] == MAX_PENDING_COMMANDS, "the checks")
        assert len(pushed) == 1  # checked back to back: one status pushed for them
        put(b"engage")  # the slots are free again
        await rig.wait_for(lambda: rig.core.counters["engage.refused.unsigned"] == MAX_PENDING_COMMANDS + 1, "one more")


async def test_samples_before_the_start_or_after_the_loop_closed_are_ignored(
    tmp_path: Path, policy: DrivingPolicy
) -> None:
    async with supervisor_rig(rig_settings(tmp_path), policy) as rig, _engage_topic(rig) as put:
        running = rig.core.loop
        closed = asyncio.new_event_loop()
        closed.close()
        try:
            for loop in (None, closed):  # not started yet; shut down
                rig.core.loop = loop
                for _ in range(2 * MAX_PENDING_COMMANDS):
                    put(b"engage")
                time.sleep(0.2)  # delivered (on the loop's thread: nothing else runs)
        finally:
            rig.core.loop = running
        assert rig.supervisor.commands_dropped == 0 and not rig.supervisor.commands
        put(b"engage")  # no pending slot was left taken
        await rig.wait_for(lambda: rig.core.counters["engage.refused.unsigned"] == 1, "the command checked")
