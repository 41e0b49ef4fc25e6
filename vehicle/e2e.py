"""AUTOSAR E2E profile 2 protection: sender-side stamping and receiver-side checking.

Layout (as in the DBC): CRC8H2F (polynomial 0x2F, init 0xFF, final xor 0xFF; crccheck's
Crc8Autosar) in byte 0, computed over bytes 1..n-1 followed by one data-ID byte; a 4-bit alive
counter in the low nibble of byte 1. The data ID changes with the counter: data_id[k] = base + k.
Each message owns a disjoint block of 16 data IDs, so a frame of one message replayed under
another (masquerade) fails its CRC. The CRC itself is cantools' implementation.

The receiver has a resynchronisation phase, as AUTOSAR E2E profile 2's SyncCounter: after any error
(a wrong CRC, a repeated counter, a counter out of sequence) the next `sync_frames` good frames are
SYNC, not accepted, and only then OK again; an error during the phase restarts it. Stricter than
profile 2's usual configuration (MaxNoNewOrRepeatedData = 0, and a CRC error starts the phase
too): a sender whose frames alternate with an injector's (valid CRCs, guessed counters) then makes
only errors and SYNC frames, which a leaky strike count takes to its limit, instead of an
accepted frame after every error that takes the strike off again.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from cantools.autosar.end_to_end import apply_profile2_crc, compute_profile2_crc

COUNTER_MODULO = 16  # 4-bit alive counter
DEFAULT_MAX_DELTA_COUNTER = 2  # accept at most one lost frame between two received ones
# good frames after an error before frames are accepted again: 2 keeps one injected frame in 5
# absorbable by a 5-strike leaky count (2 strikes, 2 SYNC, 2 OK) and an alternating one not
DEFAULT_SYNC_FRAMES = 2


def data_id_list(base: int) -> tuple[int, ...]:
    """The 16 data IDs of a message whose block starts at `base`."""
    if not 0 <= base <= 0xFF - (COUNTER_MODULO - 1):
        raise ValueError(f"data ID base {base} leaves no room for 16 IDs in a byte")
    return tuple(base + k for k in range(COUNTER_MODULO))


def counter_of(payload: bytes | bytearray) -> int:
    """The alive counter of a protected payload."""
    return payload[1] & 0x0F


def compute_crc(payload: bytes | bytearray, data_ids: tuple[int, ...]) -> int:
    """The profile 2 CRC that `payload` (its byte 0 ignored) should carry."""
    crc = compute_profile2_crc(bytes(payload), data_ids[counter_of(payload)])
    if crc is None:  # cantools returns None below two bytes
        raise ValueError("an E2E-protected payload needs at least 2 bytes")
    return crc


def protect(payload: bytes | bytearray, data_ids: tuple[int, ...]) -> bytes:
    """`payload` (counter already in byte 1) with its CRC written into byte 0."""
    protected = apply_profile2_crc(bytes(payload), data_ids[counter_of(payload)])
    if protected is None:  # cantools returns None below two bytes
        raise ValueError("an E2E-protected payload needs at least 2 bytes")
    return bytes(protected)


class E2EStatus(enum.Enum):
    """Receiver verdict on one frame (AUTOSAR E2E_P02CheckStatusType)."""

    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"  # accepted; frames were lost within the allowed delta
    INITIAL = "initial"  # first frame after start or reset(); accepted
    REPEATED = "repeated"  # same counter as the last frame: a frozen or repeated sender
    WRONG_SEQUENCE = "wrong_sequence"  # counter jumped too far (or went backwards)
    WRONG_CRC = "wrong_crc"  # corruption or masquerade
    SYNC = "sync"  # CRC and counter good, but within the resynchronisation after an error; not accepted

    @property
    def accepted(self) -> bool:
        return self in (E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL)


@dataclass
class E2EReceiver:
    """Checks the CRC and counter sequence of one message stream."""

    data_ids: tuple[int, ...]
    max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER
    sync_frames: int = DEFAULT_SYNC_FRAMES
    _last_counter: int | None = None
    _sync_left: int = 0  # good frames still needed before OK (the resynchronisation phase)

    def reset(self) -> None:
        """Forget the sequence: the next valid frame is INITIAL."""
        self._last_counter = None
        self._sync_left = 0

    @property
    def synchronising(self) -> bool:
        """Within the resynchronisation phase after an error."""
        return self._sync_left > 0

    def check(self, payload: bytes | bytearray) -> E2EStatus:
        status = self._judge(payload)
        if not status.accepted:
            self._sync_left = self.sync_frames  # (re)start the phase
        elif self._sync_left > 0:
            self._sync_left -= 1
            return E2EStatus.SYNC
        return status

    def _judge(self, payload: bytes | bytearray) -> E2EStatus:
        if len(payload) < 2 or payload[0] != compute_crc(payload, self.data_ids):
            return E2EStatus.WRONG_CRC
        counter = counter_of(payload)
        last, self._last_counter = self._last_counter, counter
        if last is None:
            return E2EStatus.INITIAL
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            return E2EStatus.REPEATED
        if delta == 1:
            return E2EStatus.OK
        if delta <= self.max_delta_counter:
            return E2EStatus.OK_SOME_LOST
        return E2EStatus.WRONG_SEQUENCE  # the sequence goes on from this counter, after the SYNC phase


@dataclass
class AliveCounter:
    """Sender-side 4-bit alive counter."""

    value: int = 0

    def next(self) -> int:
        current = self.value
        self.value = (self.value + 1) % COUNTER_MODULO
        return current
