"""Health supervision and the engage state machine: minimum-risk stop, re-arm, auto engage.

Execution context: the event loop. `supervise` runs before every control step's bookkeeping;
`request_engage` is called on the loop (the engage topic's handler, tests, the demo's operator);
the re-arm's engage is a loop timer. The one exception is `on_engage_sample`, the engage topic's
Zenoh callback: it only copies the key and the bytes and hands them to the loop
(`call_soon_threadsafe`), where `handle_command` checks them (`CommandGate`: signed by an operator
key, addressed to this vehicle, fresh, not replayed) before obeying.

It owns the engage bookkeeping (`reasons`, the re-arm timer, the last engage time, whether the
start-up auto engage happened, the CAN bus-lost count acted on). It reads the count of Enable=0
ticks from the CAN sender thread through `CanTicks.disabled_ticks` (`Shared`), and drives the
envelope through `CanBridge` (engage / disengage / degrade, under the sender's lock).

Safety: while engaged, any health problem starts the minimum-risk stop and latches (the
envelope's DEGRADED, then SAFE_STOP); re-engagement needs an explicit engage. An ECU in its safe
state leaves it only on an enable edge: an engage from a standstill sends Enable=0 first.

The stop runs to standstill: an engage or a disengage during it is refused with the reason; a
disengage while engaged and moving starts it (Enable=0 at speed would leave the ECUs holding the
speed). An
engage clears only the latched faults whose cause is gone (`causes`: the bus connected, the ECUs
reporting, no foreign frame for a while, the steering following, the control path alive); the
others stay latched and are the refusal's reasons, on the status too.

`watch` runs from a task of its own (`daemon:supervise`, every control period), not only with
the control steps: a control step that never returns is noticed (`CONTROL_HUNG`).
"""

from __future__ import annotations

import asyncio
import collections
import functools
import math
import threading
import time
from collections.abc import Callable
from typing import Literal

import zenoh

from bridge.can.safety import EngagementState
from bridge.daemon.command_counters import CounterStore
from bridge.daemon.core import Core
from bridge.daemon.health import (
    CAN_LOST,
    CONTROL_HUNG,
    CONTROL_INVALID,
    CONTROL_STALE,
    ECU_FAULT,
    FOREIGN_FRAME,
    LOG_FAILED,
    STEERING_MISMATCH,
    FaultCause,
)
from bridge.daemon.latency import CanTicks
from bridge.daemon.liveness import ControlLiveness
from bridge.daemon.operator_commands import CommandGate
from bridge.wire.messages import CommandResult
from vehicle.can_db import POWERTRAIN_STATUS, STEERING_STATUS, EcuState

ENGAGE_SUFFIX = "engage"  # lvd/<vehicle>/engage: a signed command (bridge.wire.signed)
COMMAND_RESULTS = 8  # the latest command results on the status
MAX_PENDING_COMMANDS = 8  # engage-key payloads handed to the loop, not checked yet; more are dropped (a flood)
COMMAND_STATUS_MIN_S = 0.1  # s between statuses pushed for commands (a flood waits for the periodic one)
REFUSAL_LOG_S = 1.0  # s between refusal events of one reason (the rest counted, and said in the next)
# m/s: standing (the powertrain's lag approaches 0 only asymptotically: from 3 m/s ~2.5 s to this)
STANDSTILL_MPS = 0.05
ECU_REARM_TICKS = 5  # Enable=0 command ticks sent before the enable edge that clears an ECU safe state
ECU_ENGAGE_GRACE_S = 0.25  # s after an engage for the ECUs to report ACTIVE (status every 10-20 ms)


class Supervisor:
    """Degrade on a health problem while engaged; engage on request (or once at start-up)."""

    def __init__(self, core: Core, ticks: CanTicks, has_vision: Callable[[], bool], liveness: ControlLiveness) -> None:
        self._core = core
        self._ticks = ticks
        self._has_vision = has_vision  # a vision output exists (the loop's latest one)
        self._liveness = liveness
        self.reasons: list[str] = []  # why degraded (last supervision), or why the last engage was refused
        self._auto_engaged = False
        self._bus_lost_seen = 0  # CanLink "bus_lost" count already acted on
        self._foreign_seen = 0  # foreign frames on our command IDs already acted on
        self._stale_seen = 0  # the sender's "stale_request" count already acted on
        bridge = core.bridge
        # each latched fault's cause, checked at an engage (None: gone); faults not named here clear
        self.causes: dict[str, FaultCause] = {
            CAN_LOST: lambda: None if bridge.link.connected else "CAN bus not connected",
            ECU_FAULT: lambda: "; ".join(self.ecu_problems(self._loop().time(), engaged=False)) or None,
            STEERING_MISMATCH: bridge.tracking.present,
            FOREIGN_FRAME: lambda: bridge.foreign.present(self._loop().time()),
            CONTROL_STALE: liveness.stale,
            CONTROL_INVALID: liveness.invalid,
            CONTROL_HUNG: liveness.hung,
            LOG_FAILED: self._log_failure,
        }
        self._engaged_at: float | None = None  # loop time of the last engage
        engage = core.settings.engage
        store = CounterStore(core.settings.counter_file)
        self.gate = CommandGate(core.settings.vehicle, engage.public_keys(), engage.command_max_validity_s, store=store)
        self.commands: collections.deque[CommandResult] = collections.deque(maxlen=COMMAND_RESULTS)
        self.on_command: Callable[[], None] | None = None  # after each command (the status goes out at once)
        self._last_action = ""  # what the last accepted engage/disengage did
        self._pending_lock = threading.Lock()  # the Zenoh thread and the loop: _pending, commands_dropped
        self._pending = 0
        self.commands_dropped = 0  # engage-key payloads dropped unread: MAX_PENDING_COMMANDS in flight
        self._pushed_at = -math.inf  # loop time of the last status pushed for a command
        self._refusal_logged: dict[str, float] = {}  # reason -> loop time of its last event
        self._refusals_unlogged: collections.Counter[str] = collections.Counter()
        self._rearm: asyncio.TimerHandle | None = None  # the engage that follows a re-arm

    @property
    def engaged_at(self) -> float | None:
        """Loop time of the last engage (None: never engaged)."""
        return self._engaged_at

    def _loop(self) -> asyncio.AbstractEventLoop:
        loop = self._core.loop
        assert loop is not None
        return loop

    def close(self) -> None:
        if self._rearm is not None:
            self._rearm.cancel()
            self._rearm = None

    def ecu_problems(self, now_loop: float, *, engaged: bool) -> list[str]:
        """ECU status problems: not reporting; while engaged (after the engage grace), not ACTIVE."""
        status = self._core.bridge.status
        settled = self._engaged_at is not None and now_loop - self._engaged_at >= ECU_ENGAGE_GRACE_S
        problems = []
        for name in (STEERING_STATUS, POWERTRAIN_STATUS):
            latest = status.latest.get(name)
            if not status.alive(name, now_loop):
                problems.append(f"{name} not received")
            elif latest is None or not engaged or not settled:
                continue
            elif latest.state is EcuState.SAFE_STATE:
                problems.append(f"{name}: ECU in its safe state ({latest.fault.name})")
            elif latest.state is not EcuState.ACTIVE:
                problems.append(f"{name}: ECU not active ({latest.state.name})")
        return problems

    def _ecus_in_safe_state(self) -> list[str]:
        """`<status frame> (<fault>)` of each ECU whose latest status is its safe state."""
        return [
            f"{name} ({latest.fault.name})"
            for name, latest in self._core.bridge.status.latest.items()
            if latest.state is EcuState.SAFE_STATE
        ]

    def _log_failure(self) -> str | None:
        """The log writer's failure while logging is required (`log.required`), else None."""
        writer = self._core.log
        if writer is None or not self._core.settings.log.required:
            return None
        error = writer.error
        return None if error is None else f"log writer failed, nothing is recorded: {error}"

    def watch(self) -> None:
        """Supervision without the start-up auto engage: the `daemon:supervise` task's, every
        control period, whether or not control steps run."""
        self.supervise(auto_engage=False)

    def _raise_faults(self, mono: float, state: EngagementState) -> None:
        """Latch the faults seen since the last supervision."""
        health, bridge = self._core.health, self._core.bridge
        if state is EngagementState.ENGAGED:
            ecu = self.ecu_problems(self._loop().time(), engaged=True)
            if ecu:
                health.raise_fault(ECU_FAULT, mono, "; ".join(ecu))
            lost = bridge.link.counters["bus_lost"]
            if not bridge.link.connected or lost > self._bus_lost_seen:
                health.raise_fault(CAN_LOST, mono, "CAN bus lost")
            hung = self._liveness.hung(mono)
            if hung is not None:
                health.raise_fault(CONTROL_HUNG, mono, hung)
        self._bus_lost_seen = bridge.link.counters["bus_lost"]
        if bridge.steering_fault is not None:  # judged only while our output is enabled
            health.raise_fault(STEERING_MISMATCH, mono, bridge.steering_fault)
            bridge.steering_fault = None
        foreign = bridge.foreign.counts.total()
        if foreign > self._foreign_seen:
            health.raise_fault(FOREIGN_FRAME, mono, bridge.foreign.present(self._loop().time()) or "")
        self._foreign_seen = foreign
        failure = self._log_failure()
        if failure is not None and LOG_FAILED not in health.faults:  # a dead writer stays dead: latched once
            health.raise_fault(LOG_FAILED, mono, failure)
            self._core.event("error", "log", failure)
        stale = bridge.sender.counters["stale_request"]  # the sender degraded on its own tick
        if stale > self._stale_seen:
            health.raise_fault(CONTROL_STALE, mono, self._liveness.stale(mono) or "control request too old")
        self._stale_seen = stale

    def supervise(self, *, auto_engage: bool = True) -> None:
        mono = time.monotonic()
        state = self._core.bridge.state
        self._raise_faults(mono, state)
        reasons = self._core.health.degraded_reasons(mono)
        if not self._has_vision():
            reasons.append("vision: no output yet")
        self.reasons = reasons
        if state is EngagementState.ENGAGED and reasons:
            self._core.counters["degraded"] += 1
            self._core.bridge.degrade("; ".join(reasons))
            self._core.event("warning", "safety", "minimum-risk stop: " + "; ".join(reasons), reasons=reasons)
        elif (
            auto_engage
            and state is EngagementState.DISENGAGED
            and self._core.settings.engage.mode == "auto"
            and not self._auto_engaged
            and not reasons
            and not self.ecu_problems(self._loop().time(), engaged=False)
            and self._rearm is None
        ):
            self._engage("auto-engage at start-up")

    def _engage(self, why: str, *, rearm: bool = True) -> bool:
        """Engage if healthy. An ECU in its safe state leaves it only on an enable edge (Enable=0
        frames, then Enable=1): from a standstill the daemon sends Enable=0 for ECU_REARM_TICKS
        first and engages after them by itself (`rearm`; one try)."""
        self._rearm = None
        bridge = self._core.bridge
        if bridge.state is EngagementState.ENGAGED:
            return True  # already: the envelope must not be re-seeded while engaged
        if bridge.state is EngagementState.DEGRADED:
            return self._refuse([f"minimum-risk stop in progress ({bridge.envelope.reason}): engage at standstill"])
        mono, now = time.monotonic(), self._loop().time()
        remaining = self._core.health.clear_resolved(self.causes)
        reasons = self._core.health.degraded_reasons(mono)
        reasons += self.ecu_problems(now, engaged=False)
        for name, cause in (
            (CONTROL_HUNG, self._liveness.hung(mono)),
            (CONTROL_INVALID, self._liveness.invalid()),
            (CONTROL_STALE, self._liveness.stale(mono)),
        ):
            if cause is not None and name not in remaining:  # present, though not latched (yet)
                reasons.append(f"{name}: {cause}")
        if not self._has_vision():
            reasons.append("vision: no output yet")
        safe = self._ecus_in_safe_state()
        needs_rearm = bool(safe) and self._ticks.disabled_ticks.get() < ECU_REARM_TICKS
        if needs_rearm and not rearm:
            reasons.append(f"ECU still in its safe state after re-arming: {', '.join(safe)}")
        if reasons:
            return self._refuse(reasons)
        if needs_rearm:
            self._core.bridge.disengage("re-arming ECUs in their safe state")
            delay = (ECU_REARM_TICKS + 2) * self._core.bridge.sender.period
            self._rearm = self._loop().call_later(
                delay, functools.partial(self._engage, f"{why}, ECUs re-armed", rearm=False)
            )
            self._core.event(
                "info",
                "safety",
                f"ECU in its safe state: {', '.join(safe)}; re-arming with Enable=0, engaging in {1e3 * delay:.0f} ms",
            )
            return False
        # the bridge refuses for ECUs not reporting at `now` (checked above, at the same time), a
        # state other than DISENGAGED or SAFE_STOP (checked above; nothing since ran), or a
        # non-finite measurement (a DBC-decoded value never is): it cannot refuse here
        engaged = self._core.bridge.engage(now)
        assert engaged, "the envelope refused an engage the supervisor had checked"
        self._engaged_at = now
        self._auto_engaged = True  # engaged once, by whatever means: no auto-engage after this
        self._core.counters["engaged"] += 1
        self._core.event("info", "safety", f"engaged ({why})")
        return True

    def _refuse(self, reasons: list[str]) -> bool:
        """An engage refused: the reasons in the log, the events and the status (until the next
        supervision, whose reasons keep the latched faults among them)."""
        self._core.counters["engage.refused"] += 1
        self.reasons = reasons
        self._core.event("warning", "safety", "engage refused: " + "; ".join(reasons), reasons=reasons)
        return False

    def request_engage(self, engage: bool, why: str = "request") -> bool:
        """An explicit engage or disengage (from the engage topic or a caller on the loop). A
        disengage during the minimum-risk stop is refused (False): the stop runs to standstill. A
        disengage while engaged and moving starts that stop (True) instead of dropping Enable at
        speed, which would leave the ECUs holding the speed; at standstill it disengages."""
        if engage:
            if self._rearm is not None:
                self._last_action = "an engage after re-arming the ECUs is on its way"
                return False
            done = self._engage(why)
            if done:
                self._last_action = "engaged"
            elif self._rearm is not None:
                self._last_action = "re-arming the ECUs in their safe state (Enable=0), then engaging"
            else:
                self._last_action = "; ".join(self.reasons)
            return done
        if self._rearm is not None:
            self._rearm.cancel()
            self._rearm = None
        bridge = self._core.bridge
        powertrain = bridge.status.powertrain
        speed = abs(powertrain.value) if powertrain is not None else math.inf  # m/s; unknown: moving
        if bridge.state is EngagementState.ENGAGED and speed > STANDSTILL_MPS:
            bridge.degrade(f"{why}: minimum-risk stop to standstill")
            self._last_action = f"moving at {speed:.2f} m/s: minimum-risk stop to standstill, then disengage again"
            self._core.event("info", "safety", f"{why} while moving: {self._last_action}")
            return True
        if not bridge.disengage(why):
            self._core.counters["disengage.refused"] += 1
            self._last_action = "disengage refused: the minimum-risk stop runs to standstill"
            self._core.event("warning", "safety", f"disengage refused ({why}): the minimum-risk stop continues")
            return False
        self._last_action = "disengaged"
        self._core.event("info", "safety", f"disengaged ({why})")
        return True

    def on_engage_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: hand the command (its key and bytes, checked on the loop) to the loop, at
        most MAX_PENDING_COMMANDS at a time (a flood must not queue work on the loop without bound)."""
        loop = self._core.loop
        if loop is None:  # not started yet
            return
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with self._pending_lock:
            if self._pending >= MAX_PENDING_COMMANDS:
                self.commands_dropped += 1
                return
            self._pending += 1
        try:
            loop.call_soon_threadsafe(self._command_on_loop, key, payload)
        except RuntimeError:  # the loop is closed (the daemon has shut down)
            with self._pending_lock:
                self._pending -= 1

    def _command_on_loop(self, key: str, payload: bytes) -> None:
        with self._pending_lock:
            self._pending -= 1
        self.handle_command(key, payload)

    def handle_command(self, key: str, payload: bytes) -> CommandResult:
        """A command from the engage key: obeyed when the gate accepts it, else refused, counted
        (`engage.refused.<reason>`) and logged; the result goes on the status at once."""
        verdict = self.gate.check(key, payload)
        command = verdict.command
        outcome: Literal["accepted", "refused", "pending"]
        if verdict.reason is not None:
            self._core.counters[f"engage.refused.{verdict.reason}"] += 1
            outcome, reason = "refused", f"{verdict.reason}: {verdict.detail}"
            self._log_refusal(verdict.reason, reason)
        else:
            assert command is not None
            why = f"{command.command} by operator {command.key_id} (counter {command.counter})"
            done = self.request_engage(command.command == "engage", why)
            pending = not done and command.command == "engage" and self._rearm is not None  # re-arming first
            outcome = "accepted" if done else "pending" if pending else "refused"
            reason = self._last_action
        result = CommandResult(
            stamp=time.time(),
            key_id="" if command is None else command.key_id,
            counter=0 if command is None else command.counter,
            command="" if command is None else command.command,
            outcome=outcome,
            reason=reason,
        )
        self.commands.append(result)
        now = self._loop().time()
        if self.on_command is not None and now - self._pushed_at >= COMMAND_STATUS_MIN_S:
            self._pushed_at = now
            self.on_command()
        return result

    def _log_refusal(self, reason: str, text: str) -> None:
        """A warning event per refused command, at most one per reason and REFUSAL_LOG_S (the
        counters have them all)."""
        now = self._loop().time()
        if now - self._refusal_logged.get(reason, -math.inf) < REFUSAL_LOG_S:
            self._refusals_unlogged[reason] += 1
            return
        self._refusal_logged[reason] = now
        more = self._refusals_unlogged.pop(reason, 0)
        suffix = f" ({more} more refused for this reason since the last report)" if more else ""
        self._core.event("warning", "safety", f"engage topic: command refused ({text}){suffix}", reason=reason)
