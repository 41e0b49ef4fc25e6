import pytest

from vehicle.can_db import (
    LONGITUDINAL_COMMAND,
    STEERING_COMMAND,
    FrameDecoder,
    FrameEncoder,
    database,
    frame_spec,
    frame_spec_by_id,
)
from vehicle.e2e import E2EReceiver, E2EStatus, compute_crc, data_id_list, protect

ALL_FRAMES = [str(m.name) for m in database().messages]


def test_crc8h2f_known_vector() -> None:
    # CRC8H2F check value from the AUTOSAR CRC specification: "123456789" -> 0xDF.
    from crccheck.crc import Crc8Autosar

    assert Crc8Autosar.calc(b"123456789") == 0xDF
    payload = bytes([0x00, 0x05, 1, 2, 3, 4, 5, 6])
    assert compute_crc(payload, data_id_list(16)) == Crc8Autosar.calc(payload[1:] + bytes([16 + 5]))


def test_every_frame_is_protected_and_periodic() -> None:
    bases = set()
    for name in ALL_FRAMES:
        spec = frame_spec(name)
        names = {s.name for s in spec.message.signals}
        assert {"CRC", "Counter"} <= names
        assert spec.message.get_signal_by_name("CRC").start == 0
        assert spec.message.get_signal_by_name("Counter").start == 8
        assert spec.period > 0
        bases.add(spec.data_ids[0])
        assert frame_spec_by_id(spec.frame_id) == spec
    assert len(bases) == len(ALL_FRAMES)
    ids = [i for name in ALL_FRAMES for i in frame_spec(name).data_ids]
    assert len(ids) == len(set(ids)), "data ID blocks overlap: masquerade would pass"
    assert frame_spec_by_id(0x7FF) is None


def test_counter_advances_and_wraps() -> None:
    enc = FrameEncoder(frame_spec(STEERING_COMMAND))
    dec = FrameDecoder(frame_spec(STEERING_COMMAND))
    statuses = [dec.decode(enc.encode({"Enable": 1, "SteeringAngleCmd": 0.01 * i})) for i in range(40)]
    assert statuses[0].status is E2EStatus.INITIAL
    assert all(s.status is E2EStatus.OK for s in statuses[1:])
    assert [s.signals["Counter"] for s in statuses[:18]] == [*range(16), 0, 1]
    assert statuses[5].signals["SteeringAngleCmd"] == pytest.approx(0.05)


def test_receiver_verdicts() -> None:
    ids = data_id_list(16)
    frames = [protect(bytes([0, k % 16, 7, 0, 0, 0, 0, 0]), ids) for k in range(16)]
    rx = E2EReceiver(ids)
    assert rx.check(frames[0]) is E2EStatus.INITIAL
    assert rx.check(frames[1]) is E2EStatus.OK
    assert rx.check(frames[3]) is E2EStatus.OK_SOME_LOST  # one lost
    assert rx.check(frames[3]) is E2EStatus.REPEATED
    # an error starts the resynchronisation: DEFAULT_SYNC_FRAMES good frames before OK again
    assert rx.synchronising
    assert [rx.check(frames[k]) for k in (4, 5, 6)] == [E2EStatus.SYNC, E2EStatus.SYNC, E2EStatus.OK]
    assert not rx.synchronising
    assert rx.check(frames[10]) is E2EStatus.WRONG_SEQUENCE  # three lost
    assert rx.check(frames[9]) is E2EStatus.WRONG_SEQUENCE  # backwards: the phase restarts
    assert [rx.check(frames[k]) for k in (10, 11, 12)] == [E2EStatus.SYNC, E2EStatus.SYNC, E2EStatus.OK]
    corrupt = bytearray(frames[0])
    corrupt[2] ^= 0x10
    assert rx.check(bytes(corrupt)) is E2EStatus.WRONG_CRC
    assert rx.check(frames[13]) is E2EStatus.SYNC  # a CRC error restarts the phase too
    assert rx.check(b"\x00") is E2EStatus.WRONG_CRC
    assert [rx.check(frames[k]) for k in (14, 15, 0)] == [E2EStatus.SYNC, E2EStatus.SYNC, E2EStatus.OK]
    rx.reset()
    assert rx.check(frames[2]) is E2EStatus.INITIAL
    assert rx.check(frames[3]) is E2EStatus.OK
    assert not E2EStatus.SYNC.accepted


def test_an_injector_alternating_with_the_sender_never_gets_an_accepted_frame_after_its_first() -> None:
    """Frames with valid CRCs and the counter the receiver expects next, each sent just before the
    genuine one (which is then REPEATED). Without the resynchronisation phase each injected frame
    was OK and took the strike the genuine one gave back; now only the first is accepted, the rest
    are SYNC, and every genuine frame is an error."""
    ids = data_id_list(16)
    rx = E2EReceiver(ids)
    genuine = [protect(bytes([0, k % 16, 1, 0, 0, 0, 0, 0]), ids) for k in range(40)]
    injected = [protect(bytes([0, k % 16, 9, 0, 0, 0, 0, 0]), ids) for k in range(40)]
    assert rx.check(genuine[0]) is E2EStatus.INITIAL
    verdicts = []
    for k in range(1, 40):
        verdicts.append((rx.check(injected[k]), rx.check(genuine[k])))
    assert verdicts[0] == (E2EStatus.OK, E2EStatus.REPEATED)
    assert all(v == (E2EStatus.SYNC, E2EStatus.REPEATED) for v in verdicts[1:])


def test_masquerade_fails_the_crc() -> None:
    steering = FrameEncoder(frame_spec(STEERING_COMMAND)).encode({"Enable": 1, "SteeringAngleCmd": 0.0})
    assert FrameDecoder(frame_spec(LONGITUDINAL_COMMAND)).decode(steering).status is E2EStatus.WRONG_CRC


def test_wrong_length_and_out_of_range_values() -> None:
    dec = FrameDecoder(frame_spec(STEERING_COMMAND))
    assert dec.decode(b"\x00\x01\x02").status is E2EStatus.WRONG_CRC
    enc = FrameEncoder(frame_spec(STEERING_COMMAND))
    with pytest.raises(Exception, match="SteeringAngleCmd"):
        enc.encode({"Enable": 1, "SteeringAngleCmd": 10.0})


def test_data_id_block_must_fit_a_byte() -> None:
    with pytest.raises(ValueError, match="data ID"):
        data_id_list(250)
