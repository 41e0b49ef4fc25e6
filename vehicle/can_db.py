"""The CAN database (vehicle/lvd.dbc) and E2E-protected encoding/decoding of its frames."""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from vehicle.e2e import AliveCounter, E2EReceiver, E2EStatus, data_id_list, protect


class EcuState(enum.IntEnum):
    """Values of the status frames' State signal."""

    STANDBY = 0  # not actuating; waits for an enable edge
    ACTIVE = 1  # follows the commands
    SAFE_STATE = 2  # fault reaction; leaves only through Enable=0 then Enable=1


class FaultCode(enum.IntEnum):
    """Values of the status frames' FaultCode signal: the cause of the last safe state."""

    NONE = 0
    WRONG_CRC = 1
    WRONG_COUNTER = 2  # repeated, out of sequence
    TIMEOUT = 3


DBC_PATH = Path(__file__).with_name("lvd.dbc")

STEERING_COMMAND = "SteeringCommand"
LONGITUDINAL_COMMAND = "LongitudinalCommand"
CONTROLLER_HEARTBEAT = "ControllerHeartbeat"
STEERING_STATUS = "SteeringStatus"
POWERTRAIN_STATUS = "PowertrainStatus"

E2E_SIGNALS = ("CRC", "Counter")  # stamped by the codec, never by callers

Signals = Mapping[str, float | int]


@cache
def database() -> Database:
    """The parsed DBC (loaded once)."""
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert isinstance(db, Database)
    return db


@dataclass(frozen=True)
class FrameSpec:
    """One DBC message with its E2E data IDs and cycle time."""

    message: Message
    data_ids: tuple[int, ...]

    @property
    def name(self) -> str:
        return str(self.message.name)

    @property
    def frame_id(self) -> int:
        return int(self.message.frame_id)

    @property
    def period(self) -> float:
        """Cycle time from the DBC, s."""
        if self.message.cycle_time is None:
            raise ValueError(f"{self.name} has no GenMsgCycleTime in the DBC")
        return float(self.message.cycle_time) / 1000.0


@cache
def frame_spec(name: str) -> FrameSpec:
    message = database().get_message_by_name(name)
    if message.dbc is None or "E2EDataIdBase" not in message.dbc.attributes:
        raise ValueError(f"{name} has no E2EDataIdBase attribute in the DBC")
    base = int(message.dbc.attributes["E2EDataIdBase"].value)
    return FrameSpec(message=message, data_ids=data_id_list(base))


def frame_spec_by_id(frame_id: int) -> FrameSpec | None:
    """The spec of a frame ID, or None for an ID the DBC does not define."""
    try:
        message = database().get_message_by_frame_id(frame_id)
    except KeyError:
        return None
    return frame_spec(str(message.name))


@dataclass
class FrameEncoder:
    """Encodes one message with a fresh alive counter and CRC in every frame."""

    spec: FrameSpec
    counter: AliveCounter = field(default_factory=AliveCounter)

    def encode(self, signals: Signals) -> bytes:
        """Payload for `signals` (physical values; out-of-range values raise cantools' error)."""
        data = {**signals, "CRC": 0, "Counter": self.counter.next()}
        raw = self.spec.message.encode(data, scaling=True, strict=True)
        return protect(raw, self.spec.data_ids)


@dataclass(frozen=True)
class DecodedFrame:
    status: E2EStatus
    signals: dict[str, float | int]  # empty when the frame was rejected


@dataclass
class FrameDecoder:
    """Checks E2E protection, then decodes; a rejected frame yields no signals."""

    spec: FrameSpec
    receiver: E2EReceiver = field(init=False)

    def __post_init__(self) -> None:
        self.receiver = E2EReceiver(self.spec.data_ids)

    def decode(self, payload: bytes | bytearray) -> DecodedFrame:
        if len(payload) != self.spec.message.length:
            return DecodedFrame(E2EStatus.WRONG_CRC, {})
        status = self.receiver.check(payload)
        if not status.accepted:
            return DecodedFrame(status, {})
        decoded = self.spec.message.decode(bytes(payload), decode_choices=False, scaling=True)
        assert isinstance(decoded, dict)
        return DecodedFrame(status, {k: v for k, v in decoded.items() if isinstance(v, int | float)})
