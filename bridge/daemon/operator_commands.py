"""Which engage/disengage commands on `lvd/<vehicle>/engage` the daemon obeys.

Execution context: the event loop (the supervisor calls `check` there). A command is obeyed only
when it is signed (`bridge.wire.signed`) by one of the configured operator keys
(`engage.operator_keys`), addressed to this vehicle on this vehicle's own key (not a wildcard put),
not expired nor expiring further ahead than `engage.command_max_validity_s`, and its counter is above
the last one accepted from that key. Every refusal has a reason (REFUSALS), counted on the status
as `engage.refused.<reason>`.

The last counter per key lives in memory only: after a restart the daemon accepts any counter
again, so a command captured before the restart can be replayed until it expires; the validity cap
bounds that window (and `lvd engage` signs for 10 s by default).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from bridge.wire.signed import CommandDecodeError, SignedCommand, decode_command, verify

REFUSALS = (
    "oversized",  # larger than MAX_COMMAND_BYTES
    "unsigned",  # not a signed command (raw text such as "engage", not a JSON object, no signature)
    "malformed",  # a signed command's fields do not validate
    "wildcard_key",  # put on another key expression than lvd/<vehicle>/engage (lvd/*/engage, lvd/**)
    "no_operator_keys",  # the daemon has no operator keys: remote commands are off
    "unknown_key",  # key_id not configured
    "bad_signature",
    "wrong_vehicle",  # signed for another vehicle
    "expired",
    "too_far_future",  # expires later than now + command_max_validity_s
    "replayed",  # counter not above the last accepted from this key
)


@dataclass(frozen=True)
class Verdict:
    """A command to obey (`reason` None) or the refusal's reason and detail."""

    command: SignedCommand | None  # None when the payload did not parse
    reason: str | None = None  # one of REFUSALS
    detail: str = ""


class CommandGate:
    """Checks signed operator commands; remembers the last accepted counter per key."""

    def __init__(
        self,
        vehicle: str,
        keys: Mapping[str, Ed25519PublicKey],
        max_validity_s: float,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.vehicle = vehicle
        self.key_expr = f"lvd/{vehicle}/engage"
        self._keys = dict(keys)
        self._max_validity = max_validity_s  # s
        self._clock = clock  # wall clock, s since the UNIX epoch (the expiry's)
        self.last_counter: dict[str, int] = {}

    def check(self, key_expr: str, payload: bytes) -> Verdict:
        try:
            command = decode_command(payload)
        except CommandDecodeError as exc:
            return Verdict(None, exc.reason, str(exc).partition(": ")[2])
        if key_expr != self.key_expr:
            return Verdict(command, "wildcard_key", f"put on {key_expr!r}, not {self.key_expr!r}")
        if not self._keys:
            return Verdict(command, "no_operator_keys", "no operator keys configured (engage.operator_keys)")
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
        return Verdict(command)
