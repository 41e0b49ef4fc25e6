"""Which engage/disengage commands on `lvd/<vehicle>/engage` the daemon obeys.

Execution context: the event loop (the supervisor calls `check` there). A command is obeyed only
when it is signed (`bridge.wire.signed`) by one of the configured operator keys
(`engage.operator_keys`), addressed to this vehicle on this vehicle's own key (not a wildcard put),
not expired nor expiring further ahead than `engage.command_max_validity_s`, and its counter is above
the last one accepted from that key. Every refusal has a reason (REFUSALS), counted on the status
as `engage.refused.<reason>`.

The last counter per key is kept on disk too (`bridge.daemon.command_counters`), written before
the command is obeyed: after a restart a command captured before it is still a replay. A counter
file that does not load turns every remote command down (`counters_unreadable`); an engage whose
counter cannot be written is refused (`counter_not_saved`: obeyed, it could be replayed after a
restart), a disengage obeyed all the same (its replay could only stop the car again).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from bridge.daemon.command_counters import CounterFileError, CounterStore
from bridge.wire.signed import CommandDecodeError, SignedCommand, decode_command, verify

REFUSALS = (
    "oversized",  # larger than MAX_COMMAND_BYTES
    "unsigned",  # not a signed command (raw text such as "engage", not a JSON object, no signature)
    "malformed",  # a signed command's fields do not validate
    "wildcard_key",  # put on another key expression than lvd/<vehicle>/engage (lvd/*/engage, lvd/**)
    "no_operator_keys",  # the daemon has no operator keys: remote commands are off
    "counters_unreadable",  # the counter file did not load: remote commands are off until it is repaired
    "unknown_key",  # key_id not configured
    "bad_signature",
    "wrong_vehicle",  # signed for another vehicle
    "expired",
    "too_far_future",  # expires later than now + command_max_validity_s
    "replayed",  # counter not above the last accepted from this key
    "counter_not_saved",  # an engage whose counter could not be written to the counter file
)


@dataclass(frozen=True)
class Verdict:
    """A command to obey (`reason` None) or the refusal's reason and detail."""

    command: SignedCommand | None  # None when the payload did not parse
    reason: str | None = None  # one of REFUSALS
    detail: str = ""


class CommandGate:
    """Checks signed operator commands; remembers the last accepted counter per key (in `store`
    too, when given: loaded now, written on each acceptance)."""

    def __init__(
        self,
        vehicle: str,
        keys: Mapping[str, Ed25519PublicKey],
        max_validity_s: float,
        clock: Callable[[], float] = time.time,
        store: CounterStore | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.key_expr = f"lvd/{vehicle}/engage"
        self._keys = dict(keys)
        self._max_validity = max_validity_s  # s
        self._clock = clock  # wall clock, s since the UNIX epoch (the expiry's)
        self._store = store
        self.last_counter: dict[str, int] = {}
        self.counters_error: str | None = None  # why the counter file did not load: every command refused
        if store is not None:
            try:
                self.last_counter = store.load()
            except CounterFileError as exc:
                self.counters_error = str(exc)

    def check(self, key_expr: str, payload: bytes) -> Verdict:
        try:
            command = decode_command(payload)
        except CommandDecodeError as exc:
            return Verdict(None, exc.reason, str(exc).partition(": ")[2])
        if key_expr != self.key_expr:
            return Verdict(command, "wildcard_key", f"put on {key_expr!r}, not {self.key_expr!r}")
        if not self._keys:
            return Verdict(command, "no_operator_keys", "no operator keys configured (engage.operator_keys)")
        if self.counters_error is not None:
            return Verdict(command, "counters_unreadable", self.counters_error)
        key = self._keys.get(command.key_id)
        if key is None:
            return Verdict(command, "unknown_key", f"key id {command.key_id!r} is not configured")
        if not verify(command, key):
            return Verdict(command, "bad_signature", f"signature does not verify with key {command.key_id!r}")
        if command.vehicle != self.vehicle:
            return Verdict(command, "wrong_vehicle", f"signed for {command.vehicle!r}, this is {self.vehicle!r}")
        now = self._clock()
        if command.expires_at < now:
            return Verdict(command, "expired", f"expired {now - command.expires_at:.1f} s ago")
        if command.expires_at > now + self._max_validity:
            ahead = command.expires_at - now
            return Verdict(command, "too_far_future", f"expires in {ahead:.0f} s, at most {self._max_validity:g} s")
        last = self.last_counter.get(command.key_id)
        if last is not None and command.counter <= last:
            return Verdict(command, "replayed", f"counter {command.counter} not above {last} (key {command.key_id!r})")
        # authentic and fresh: its counter is used up, whatever the supervisor then decides
        self.last_counter[command.key_id] = command.counter
        if self._store is not None:
            try:
                self._store.save(self.last_counter)
            except OSError as exc:
                if command.command == "engage":
                    return Verdict(command, "counter_not_saved", f"{self._store.path}: {exc.strerror or exc}")
        return Verdict(command)
