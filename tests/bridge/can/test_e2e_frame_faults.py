"""The AUTOSAR E2E fault matrix, end to end on python-can `virtual` buses: the faults that corrupt
what the frames say (repetition, insertion, masquerade, incorrect sequence, corruption) and the
traffic that only shares a command's ID. The timing faults (loss, delay, blocking) are in
test_e2e_timeouts.py, re-engagement after a safe state in test_e2e_reengage.py; the rig and the
shared checks in tests/bridge/can/e2e_rig.py (which says what every test checks).

`test_frames_that_only_share_a_command_id_are_not_judged_as_commands` covers 29-bit and remote
frames that merely share the SteeringCommand ID number (bridge/sim/ecu_service.py ignores them).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import can
import pytest

from tests.bridge.can.can_gateway import Freeze, InjectAfter, InjectMessages, Rewrite, SwapPairs
from tests.bridge.can.e2e_rig import (
    EXACT,
    LONGITUDINAL,
    SPEED,
    STEER,
    STEERING,
    Rig,
    assert_never_applied,
    assert_safe_reaction,
    assert_safe_states,
    assert_tripped_before_timeout,
    bad_verdicts,
    both,
    flip_bit,
    hostile,
    signal,
    wait_safe,
)
from vehicle.can_db import FrameSpec
from vehicle.e2e import E2EStatus, compute_crc, counter_of
from vehicle.sim.ecu import MAX_STRIKES, EcuState, FaultCode, SimulatedEcu

pytestmark = pytest.mark.timeout(30)


async def test_repetition_frozen_counter_trips_wrong_counter_before_timeout(rig: Rig) -> None:
    """The gateway replays one frame (frozen counter, valid CRC) instead of the new ones. Every
    replay is REPEATED (a strike, and not a valid frame for the timeout); the 5th strike comes ~50 ms
    after the last new frame, before the 100 ms timeout: the fault is WRONG_COUNTER, never TIMEOUT."""
    await rig.engage_steady()
    ecus: tuple[SimulatedEcu, ...] = (rig.steering, rig.powertrain)
    freezes = both(lambda _spec: Freeze())
    start = rig.install(freezes)
    await wait_safe(rig, *ecus)
    entered = await assert_safe_states(rig, ecus, FaultCode.WRONG_COUNTER)
    for ecu in ecus:
        assert_tripped_before_timeout(ecu)
        got = rig.new_verdicts(ecu)
        assert got[E2EStatus.REPEATED] >= MAX_STRIKES
        assert got[E2EStatus.OK] == 1, got  # the frame that got frozen, the last new one
        assert bad_verdicts(got).keys() == {E2EStatus.REPEATED}
    await assert_safe_reaction(rig, entered)
    # the replays went on: still WRONG_COUNTER, no later TIMEOUT transition
    for ecu in ecus:
        assert ecu.fault is FaultCode.WRONG_COUNTER and len(ecu.transitions) == 2
        assert rig.new_verdicts(ecu)[E2EStatus.REPEATED] > 20
    assert_never_applied(rig, start)


async def test_insertion_out_of_sequence_frames_give_wrong_sequence(rig: Rig) -> None:
    """Extra frames with a valid CRC, a counter 8 ahead and a hostile command are inserted after
    genuine ones. Each costs two WRONG_SEQUENCE verdicts (the inserted frame, then the genuine one
    after the sequence went on from it) and two SYNC frames (the resynchronisation: not applied, no
    strike off). One in 5 frames is absorbed by the leaky strikes (2 strikes, 2 SYNC, 2 OK: ECUs
    ACTIVE); inserted after every frame, no frame passes and the ECUs trip WRONG_COUNTER. No inserted
    command is ever applied."""
    await rig.engage_steady()
    ecus: tuple[SimulatedEcu, ...] = (rig.steering, rig.powertrain)

    def inserter(every: int) -> Callable[[FrameSpec], InjectAfter]:
        return lambda spec: InjectAfter(lambda data: hostile(spec, counter_of(data) + 8), every=every)

    sparse = both(inserter(5))
    start = rig.install(sparse)
    await rig.wait_for(
        lambda: all(len(f.injected) >= 5 for f in sparse.values()),  # type: ignore[attr-defined]
        "5 insertions on each stream",
        timeout=2.0,
    )
    rig.install({}, baseline=False)
    # the genuine frame after the last insertion (WRONG_SEQUENCE), two SYNC, then two accepted ones,
    # each taking a strike off: the leaky count is back at 0
    await rig.judged_delivered(more=5)
    for ecu, fault in zip(ecus, sparse.values(), strict=True):
        assert isinstance(fault, InjectAfter)
        got = rig.new_verdicts(ecu)
        assert len(fault.injected) >= 4
        assert bad_verdicts(got) == {E2EStatus.WRONG_SEQUENCE: 2 * len(fault.injected)}, got
        assert got[E2EStatus.SYNC] == 2 * len(fault.injected), got
        assert ecu.state is EcuState.ACTIVE and ecu.fault is FaultCode.NONE
        assert ecu.monitor.strikes == 0
    rig.install(both(inserter(1)), baseline=False)
    await wait_safe(rig, *ecus)
    entered = await assert_safe_states(rig, ecus, FaultCode.WRONG_COUNTER)
    for ecu in ecus:
        assert_tripped_before_timeout(ecu)
        assert bad_verdicts(rig.new_verdicts(ecu)).keys() == {E2EStatus.WRONG_SEQUENCE}
    await assert_safe_reaction(rig, entered)
    assert_never_applied(rig, start)


async def test_insertion_of_a_duplicate_counter_gives_repeated_and_trips_wrong_counter(rig: Rig) -> None:
    """After every genuine frame another one with the same counter, a valid CRC and a hostile
    command is inserted. Each is REPEATED and rejected, and starts the resynchronisation, so the
    genuine frame after it is only SYNC (not applied, no strike taken off): the strikes climb by one
    per pair and the ECUs trip WRONG_COUNTER after 5 duplicates, before the timeout. The receiver
    cannot tell which of two frames with one counter is genuine, and an injector that sends its own
    first wins every frame a leaky count gives back; so neither is trusted until the stream is
    clean again. No hostile command is ever applied."""
    await rig.engage_steady()
    ecus: tuple[SimulatedEcu, ...] = (rig.steering, rig.powertrain)
    dups = both(lambda spec: InjectAfter(lambda data: hostile(spec, counter_of(data))))
    start = rig.install(dups)
    await wait_safe(rig, *ecus)
    entered = await assert_safe_states(rig, ecus, FaultCode.WRONG_COUNTER)
    for ecu in ecus:
        assert_tripped_before_timeout(ecu)
        got = rig.new_verdicts(ecu)
        assert bad_verdicts(got).keys() == {E2EStatus.REPEATED}, got
        assert got[E2EStatus.REPEATED] >= MAX_STRIKES
        assert got[E2EStatus.SYNC] >= MAX_STRIKES - 1, got  # the genuine frames between the duplicates
        assert got[E2EStatus.OK] <= 1, got  # the genuine frame before the first duplicate
    await assert_safe_reaction(rig, entered)
    assert_never_applied(rig, start)


async def test_masquerade_steering_payload_under_the_longitudinal_id_is_wrong_crc(rig: Rig) -> None:
    """Each LongitudinalCommand is replaced by the current (valid) SteeringCommand payload, sent
    under the LongitudinalCommand ID. Its CRC covers the steering data ID, so the powertrain ECU
    rejects it (WRONG_CRC) and trips WRONG_CRC; the masqueraded value (0.05 rad, read as 5 m/s) is
    never applied. The steering stream is untouched and its ECU stays ACTIVE."""
    await rig.engage_steady()
    gateway = rig.gateway
    masquerade = Rewrite(lambda _data: bytes(gateway.last_seen[STEERING.frame_id].data))
    start = rig.install({LONGITUDINAL.frame_id: masquerade})
    await wait_safe(rig, rig.powertrain)
    entered = await assert_safe_states(rig, (rig.powertrain,), FaultCode.WRONG_CRC)
    assert_tripped_before_timeout(rig.powertrain)
    got = rig.new_verdicts(rig.powertrain)
    assert bad_verdicts(got).keys() == {E2EStatus.WRONG_CRC}
    assert got[E2EStatus.WRONG_CRC] >= MAX_STRIKES
    assert not got[E2EStatus.OK] and not got[E2EStatus.OK_SOME_LOST]
    # what went out: valid steering frames, which as a LongitudinalCommand would read 5 m/s
    data = masquerade.sent[0]
    assert data[0] == compute_crc(data, STEERING.data_ids) != compute_crc(data, LONGITUDINAL.data_ids)
    assert signal(LONGITUDINAL, data, "TargetSpeed") == pytest.approx(100 * STEER)
    await assert_safe_reaction(rig, entered)
    assert_never_applied(rig, start)
    # the steering ECU: unaffected
    assert rig.steering.state is EcuState.ACTIVE and len(rig.steering.transitions) == 1
    assert not bad_verdicts(rig.new_verdicts(rig.steering))
    status = rig.bridge.status.steering
    assert status is not None and status.state is EcuState.ACTIVE and status.fault is FaultCode.NONE


async def test_masquerade_crc_over_another_messages_data_id_is_wrong_crc(rig: Rig) -> None:
    """SteeringCommand frames on the right ID with the right counter, carrying a hostile angle
    (0.3 rad) under a CRC computed over the LongitudinalCommand data ID: WRONG_CRC, tripped after 5
    strikes, never applied. The powertrain stream is untouched and its ECU stays ACTIVE."""
    await rig.engage_steady()
    masquerade = Rewrite(lambda data: hostile(STEERING, counter_of(data), data_ids=LONGITUDINAL.data_ids))
    start = rig.install({STEERING.frame_id: masquerade})
    await wait_safe(rig, rig.steering)
    entered = await assert_safe_states(rig, (rig.steering,), FaultCode.WRONG_CRC)
    assert_tripped_before_timeout(rig.steering)
    got = rig.new_verdicts(rig.steering)
    assert bad_verdicts(got).keys() == {E2EStatus.WRONG_CRC}
    assert got[E2EStatus.WRONG_CRC] >= MAX_STRIKES
    assert not got[E2EStatus.OK] and not got[E2EStatus.OK_SOME_LOST]
    data = masquerade.sent[0]
    assert data[0] == compute_crc(data, LONGITUDINAL.data_ids)  # a valid CRC, for the wrong data ID
    assert signal(STEERING, data, "SteeringAngleCmd") == pytest.approx(0.3)
    await assert_safe_reaction(rig, entered)
    assert_never_applied(rig, start, powertrain=False)
    assert rig.powertrain.state is EcuState.ACTIVE and len(rig.powertrain.transitions) == 1
    assert not bad_verdicts(rig.new_verdicts(rig.powertrain))
    assert rig.powertrain.speed == pytest.approx(SPEED, abs=EXACT)


async def test_incorrect_sequence_swapped_pairs_give_wrong_sequence(rig: Rig) -> None:
    """Consecutive frames delivered in swapped pairs (n+1, n). The first n+1 comes one frame early
    and is accepted (OK_SOME_LOST); every frame after it is WRONG_SEQUENCE (back by 1, or 3 ahead), so
    the ECUs trip WRONG_COUNTER on the 5th strike (the 3rd pair): before the timeout."""
    await rig.engage_steady()
    ecus: tuple[SimulatedEcu, ...] = (rig.steering, rig.powertrain)
    start = rig.install(both(lambda _spec: SwapPairs()))
    await wait_safe(rig, *ecus)
    entered = await assert_safe_states(rig, ecus, FaultCode.WRONG_COUNTER)
    for ecu in ecus:
        assert_tripped_before_timeout(ecu)
    await assert_safe_reaction(rig, entered)
    for ecu in ecus:
        got = rig.new_verdicts(ecu)
        judged = got.total()
        assert rig.delivered_since_baseline(ecu) - 2 <= judged <= rig.delivered_since_baseline(ecu)
        assert judged >= 20
        assert got == Counter({E2EStatus.OK_SOME_LOST: 1, E2EStatus.WRONG_SEQUENCE: judged - 1}), got
    assert_never_applied(rig, start)


async def test_corruption_of_one_signal_bit_is_wrong_crc_and_never_applied(rig: Rig) -> None:
    """One bit flipped in the signal bytes (steering: +1.6384 rad; speed: +40.96 m/s). The CRC
    catches every such frame (WRONG_CRC), the value never reaches the actuators, and the 5th strike
    trips WRONG_CRC (before the timeout)."""
    await rig.engage_steady()
    ecus: tuple[SimulatedEcu, ...] = (rig.steering, rig.powertrain)
    corrupt = {STEERING.frame_id: Rewrite(flip_bit(3, 6)), LONGITUDINAL.frame_id: Rewrite(flip_bit(3, 4))}
    start = rig.install(dict(corrupt))
    await wait_safe(rig, *ecus)
    entered = await assert_safe_states(rig, ecus, FaultCode.WRONG_CRC)
    for ecu in ecus:
        assert_tripped_before_timeout(ecu)
        got = rig.new_verdicts(ecu)
        assert bad_verdicts(got).keys() == {E2EStatus.WRONG_CRC}
        assert got[E2EStatus.WRONG_CRC] >= MAX_STRIKES
        assert not got[E2EStatus.OK] and not got[E2EStatus.OK_SOME_LOST]
    # the corrupted frames, decoded without the E2E check, carry wild values
    steer_frame = corrupt[STEERING.frame_id].sent[0]
    speed_frame = corrupt[LONGITUDINAL.frame_id].sent[0]
    assert signal(STEERING, steer_frame, "SteeringAngleCmd") == pytest.approx(STEER + 1.6384)
    assert signal(LONGITUDINAL, speed_frame, "TargetSpeed") == pytest.approx(SPEED + 40.96)
    await assert_safe_reaction(rig, entered)
    assert_never_applied(rig, start)


@pytest.mark.parametrize("kind", ["extended_id", "remote_frame"])
async def test_frames_that_only_share_a_command_id_are_not_judged_as_commands(rig: Rig, kind: str) -> None:
    """Masquerade by address: other traffic whose ID number equals SteeringCommand's (0x100) but is
    not that message: a 29-bit frame 0x00000100 (say another node's diagnostics), or a remote frame
    (a request, no data). Five of them after each genuine frame (a busy bus: 0.5 ms each at
    500 kbit/s). They are not SteeringCommand frames, so the steering ECU must not judge them at all:
    no verdicts, no strikes, still ACTIVE.

    A regression test: bridge/sim/ecu_service.py `EcuService._on_frame` once handed every frame's bare
    `arbitration_id` to `SimulatedEcu.receive` regardless of `is_extended_id` and `is_remote_frame`:
    each such frame was judged WRONG_CRC (a strike), and a burst of 5 tripped the ECU into
    SAFE_STATE/WRONG_CRC while every genuine command was fine."""
    await rig.engage_steady()
    foreign = bytes(range(1, 9))

    def extras(msg: can.Message) -> list[can.Message]:
        if kind == "extended_id":
            return [can.Message(arbitration_id=msg.arbitration_id, data=foreign, is_extended_id=True)] * 5
        return [can.Message(arbitration_id=msg.arbitration_id, is_remote_frame=True, dlc=8, is_extended_id=False)] * 5

    inject = InjectMessages(extras)
    start = rig.install({STEERING.frame_id: inject})
    await rig.wait_for(lambda: len(inject.injected) >= 50, "50 frames injected", timeout=2.0)
    judged = rig.steering.monitor.verdicts.total()
    # two more genuine frames judged: the one after the last injected frames too, so those all arrived
    await rig.wait_for(lambda: rig.steering.monitor.verdicts.total() >= judged + 2, "two more frames judged")
    got = rig.new_verdicts(rig.steering)
    assert len(inject.injected) >= 50
    assert not bad_verdicts(got) and rig.steering.state is EcuState.ACTIVE, (
        f"{len(inject.injected)} frames ({kind}) with ID 0x100, which are not SteeringCommand, "
        f"were judged as SteeringCommand: verdicts {dict(got)}, steering ECU "
        f"{rig.steering.state.name}/{rig.steering.fault.name} (transitions {rig.steering.transitions}). "
        "Bug: bridge/sim/ecu_service.py EcuService._on_frame passes msg.arbitration_id to SimulatedEcu.receive "
        "without checking msg.is_extended_id / msg.is_remote_frame; fix: ignore such frames there (the DBC "
        "defines only 11-bit data frames), e.g. `if msg.is_extended_id or msg.is_remote_frame: return`."
    )
    assert_never_applied(rig, start, powertrain=False)
