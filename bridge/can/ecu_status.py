"""Controller-side reception of the ECU status frames: E2E checks, decoding, freshness.

A frame that passes its E2E check but carries a State or FaultCode outside the DBC's values (a
newer ECU, a corrupted-but-recomputed frame, an injector) is counted by reason in `invalid` and
dropped: it never raises into the receive path (on SocketCAN an exception there tears the bus down).
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

import can

from vehicle.can_db import POWERTRAIN_STATUS, STEERING_STATUS, EcuState, FaultCode, FrameDecoder, frame_spec
from vehicle.e2e import E2EStatus

STALE_PERIODS = 10  # a status older than this many of its periods is not alive
COUNTER_HISTORY = 64  # alive counters kept per status frame, to check they advance


@dataclass(frozen=True)
class EcuStatus:
    state: EcuState
    fault: FaultCode
    value: float  # measured angle (rad) or speed (m/s)
    counter: int
    time: float  # loop time of reception, s


@dataclass
class EcuStatusMonitor:
    """Latest valid status of each ECU, and counts of rejected status frames."""

    verdicts: Counter[str] = field(default_factory=Counter)
    latest: dict[str, EcuStatus] = field(default_factory=dict)
    counters_seen: dict[str, deque[int]] = field(default_factory=dict)  # last alive counters, per frame
    invalid: Counter[str] = field(default_factory=Counter)  # "<frame>.<reason>": E2E-valid, undecodable

    def __post_init__(self) -> None:
        self._decoders = {
            frame_spec(name).frame_id: (name, FrameDecoder(frame_spec(name)), signal)
            for name, signal in ((STEERING_STATUS, "MeasuredAngle"), (POWERTRAIN_STATUS, "VehicleSpeed"))
        }

    def on_frame(self, msg: can.Message, now: float) -> EcuStatus | None:
        entry = self._decoders.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame:
            return None
        name, decoder, signal = entry
        decoded = decoder.decode(bytes(msg.data))
        self.verdicts[f"{name}.{decoded.status.value}"] += 1
        if not decoded.status.accepted:
            return None
        s = decoded.signals
        try:
            state = EcuState(int(s["State"]))
        except ValueError:
            self.invalid[f"{name}.unknown_state"] += 1
            return None
        try:
            fault = FaultCode(int(s["FaultCode"]))
        except ValueError:
            self.invalid[f"{name}.unknown_fault"] += 1
            return None
        status = EcuStatus(state, fault, float(s[signal]), int(s["Counter"]), now)
        self.latest[name] = status
        self.counters_seen.setdefault(name, deque(maxlen=COUNTER_HISTORY)).append(status.counter)
        return status

    def rejected(self) -> int:
        """Status frames that failed their E2E check or carried values outside the DBC's."""
        bad = {E2EStatus.WRONG_CRC.value, E2EStatus.REPEATED.value, E2EStatus.WRONG_SEQUENCE.value}
        failed = sum(n for key, n in self.verdicts.items() if key.rsplit(".", 1)[1] in bad)
        return failed + self.invalid.total()

    def alive(self, name: str, now: float) -> bool:
        status = self.latest.get(name)
        return status is not None and now - status.time <= STALE_PERIODS * frame_spec(name).period

    @property
    def steering(self) -> EcuStatus | None:
        return self.latest.get(STEERING_STATUS)

    @property
    def powertrain(self) -> EcuStatus | None:
        return self.latest.get(POWERTRAIN_STATUS)
