"""The safety envelope in front of CAN transmission.

Every actuator command passes through :class:`SafetyEnvelope` once per CAN tick. The envelope
owns the engagement state machine and guarantees, for every :class:`EnvelopeOutput` it emits:

- every value is a finite ``float``;
- ``|steer_angle| <= max_steer`` and ``0 <= speed <= max_speed`` (no reverse);
- at speed, the steering a request or the stop moves to is capped further by the preset's
  ``max_lateral_accel`` (``|steer| <= atan(a L / v^2)``) and its rate by ``max_lateral_jerk``
  (``|d steer / dt| <= j L / v^2``), with ``v`` the larger of the last output's speed and this
  one's: an angle the tyres cannot hold at that speed, or a swerve, never goes out
  (``speed_limited_steer``). An angle already beyond the cap (picked up at an engage) is only
  moved towards it, at the rate limit, never jumped;
- the change from the reference output is within the rate limits:
  ``|d steer_angle| <= max_steer_rate * dt`` and
  ``-max_decel * dt <= d speed <= max_accel * dt``, with ``dt`` the tick's ``elapsed`` time
  clamped to ``[0, period]`` (one ``period`` when not given): an event-triggered send between two
  cyclic ticks moves the actuators only as far as the time since the last output allows, and a
  late tick never catches up.

The reference is the previously emitted output, except at an engage edge: after a successful
:meth:`SafetyEnvelope.engage` the reference is the measured state (clamped) handed to ``engage``,
so the actuators are picked up where they are and never see a jump. The first output after an
engage equals that measured state: that tick's request is only checked for non-finite values,
and is applied (rate-limited) from the next tick on. A degrade or disengage before that first
tick starts its ramp from the measured state instead.

States (the integer values go on CAN):

- DISENGAGED: ``enable`` False. Steering held at the last output; speed ramps to 0 at
  ``max_decel`` (the ECUs ignore the values, but the stream stays within every limit).
- ENGAGED: requests are clamped to the actuator limits, then rate-limited. A missing request
  (None) holds the last output. A request with a non-finite field means the controller is broken:
  it is rejected and the envelope degrades on the same tick.
- DEGRADED: the minimum-risk stop. Requests are ignored; speed ramps down by ``stop_decel * dt``
  per tick, the tick that reaches 0 emits SAFE_STOP. Steering moves, rate-limited and clamped, to
  the stop's own target (:meth:`SafetyEnvelope.steer_stop`: the daemon's pure pursuit along the
  route), and is held where there is none (a non-finite target counts as none). The stop latches: an
  engage is refused, and a disengage too (Enable=0 would leave the ECUs holding their speed)
  unless forced (the daemon's shutdown).
- SAFE_STOP: standstill after a degrade; speed 0, steering held, until an explicit engage or
  disengage.

Pure code: no I/O, no clocks, no logging. Time is the caller's ``elapsed`` (at most ``period``).
"""

from __future__ import annotations

import enum
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from vehicle.params import VehicleParams
from vehicle.steer_caps import CAP_MIN_SPEED, angle_cap, lateral_limits, rate_cap

__all__ = ["CAP_MIN_SPEED", "COUNTER_NAMES", "ActuatorRequest", "EngagementState", "EnvelopeOutput", "SafetyEnvelope"]


class EngagementState(enum.IntEnum):
    """Engagement state; the values are sent on CAN, do not renumber."""

    DISENGAGED = 0
    ENGAGED = 1
    DEGRADED = 2  # minimum-risk stop in progress: steering to the stop's target, decelerating at <= stop_decel
    SAFE_STOP = 3  # standstill reached after a degrade; holds until an explicit engage or disengage


@dataclass(frozen=True, slots=True)
class ActuatorRequest:
    """What a controller asks for."""

    steer_angle: float  # front-wheel angle, rad (+ = left)
    speed: float  # target speed, m/s


@dataclass(frozen=True, slots=True)
class EnvelopeOutput:
    """What goes on CAN this tick."""

    enable: bool  # actuators engaged: True in ENGAGED, DEGRADED, SAFE_STOP; False when DISENGAGED
    steer_angle: float  # rad, finite, |.| <= max_steer, |delta per tick| <= max_steer_rate * period
    speed: float  # m/s, finite, in [0, max_speed], delta per tick in [-max_decel, max_accel] * period
    state: EngagementState
    reason: str  # why the last state change happened ("" when none yet)


# Names of the event counters, all present (from 0) in SafetyEnvelope.counters.
COUNTER_NAMES: tuple[str, ...] = (
    "ticks",  # step() calls
    "engages",  # successful engage() calls
    "engage_refused",  # engage() refused: ENGAGED, DEGRADED (the stop runs to standstill), a non-finite measurement
    "disengages",  # transitions to DISENGAGED
    "disengage_refused",  # disengage() during the minimum-risk stop (not forced): the stop goes on
    "degrades",  # transitions ENGAGED -> DEGRADED (degrade() or a non-finite request)
    "degrade_ignored",  # degrade() outside ENGAGED (no state change)
    "safe_stops",  # transitions DEGRADED -> SAFE_STOP
    "rejected_nonfinite",  # ENGAGED requests with a non-finite field
    "held_no_request",  # ENGAGED ticks without a request (last output held)
    "ignored_requests",  # requests handed to step() outside ENGAGED
    "clamped_steer",  # steering clamped to +-max_steer (requests and engage measurements)
    "clamped_speed",  # speed clamped to [0, max_speed] (requests and engage measurements)
    "rate_limited_steer",  # steering change cut to max_steer_rate * period
    "rate_limited_speed",  # speed change cut to max_accel * period or max_decel * period
    "stop_steered",  # DEGRADED ticks that moved the steering towards the stop's target
    "speed_limited_steer",  # steering target or rate cut by the lateral acceleration or jerk cap at the speed
)


def _as_finite(value: object) -> float | None:
    """``value`` as a builtin float; None unless it is a finite real number (NaN, inf, 10**400, "1")."""
    if not isinstance(value, numbers.Real):
        return None
    try:
        result = float(value)
    except OverflowError:  # an int or Fraction beyond the float range
        return None
    return result if math.isfinite(result) else None


def _clamp(value: float, low: float, high: float) -> float:
    return low if value < low else high if value > high else value


class SafetyEnvelope:
    """Clamps and rate-limits actuator commands and runs the engagement state machine.

    Starts DISENGAGED with steering 0 rad and speed 0 m/s. Call :meth:`step` once per CAN tick.
    """

    def __init__(self, params: VehicleParams, period: float) -> None:
        tick = _as_finite(period)
        if tick is None or tick <= 0:
            raise ValueError(f"period must be a finite number of seconds > 0, got {period!r}")
        self._params = params
        self._period = tick  # s
        self._accel_step = params.max_accel * self._period  # largest speed increase per tick, m/s
        self._decel_step = params.max_decel * self._period  # largest speed decrease per tick, m/s
        self._stop_step = params.stop_decel * self._period  # speed decrease per tick when DEGRADED, m/s
        # the speed caps' lateral acceleration (m/s^2) and jerk (m/s^3), inf where the preset has none
        self._lat_accel, self._lat_jerk = lateral_limits(params)
        self._state = EngagementState.DISENGAGED
        self._reason = ""  # why the last state change happened
        self._steer = 0.0  # reference steering: last output, or the measured value at an engage edge, rad
        self._speed = 0.0  # reference speed: last output, or the measured value at an engage edge, m/s
        self._engage_edge = False  # True between a successful engage() and the next step()
        self._stop_steer: float | None = None  # DEGRADED: the steering target of the stop, rad (None: hold)
        self._counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)

    @property
    def params(self) -> VehicleParams:
        return self._params

    @property
    def period(self) -> float:
        """Tick, s."""
        return self._period

    @property
    def state(self) -> EngagementState:
        return self._state

    @property
    def reason(self) -> str:
        """Why the last state change happened ("" when none yet)."""
        return self._reason

    @property
    def counters(self) -> Mapping[str, int]:
        """A read-only snapshot of the event counters (keys: COUNTER_NAMES)."""
        return MappingProxyType(dict(self._counters))

    def engage(self, measured_steer: float, measured_speed: float) -> bool:
        """Engage from DISENGAGED or SAFE_STOP, starting from the measured actuator state.

        The measured steering angle (rad) and speed (m/s) are clamped to the limits and become the
        reference of the next tick's rate limits; the first output after engaging equals them.
        Returns False, changing nothing, when already ENGAGED (the output is never re-seeded while
        engaged: that could be a jump), DEGRADED (the minimum-risk stop runs to standstill first),
        or when a measurement is not finite.
        """
        steer = _as_finite(measured_steer)
        speed = _as_finite(measured_speed)
        busy = self._state in (EngagementState.ENGAGED, EngagementState.DEGRADED)
        if busy or steer is None or speed is None:
            self._counters["engage_refused"] += 1
            return False
        self._steer = self._clamp_steer(steer)
        self._speed = self._clamp_speed(speed)
        self._engage_edge = True
        self._transition(EngagementState.ENGAGED, "engaged", "engages")
        return True

    def disengage(self, reason: str = "", *, force: bool = False) -> bool:
        """Go to DISENGAGED (enable False); a no-op when already DISENGAGED. During the minimum-risk
        stop (DEGRADED) only with `force`: otherwise counted and refused (False), the stop goes on."""
        if self._state is EngagementState.DEGRADED and not force:
            self._counters["disengage_refused"] += 1
            return False
        if self._state is not EngagementState.DISENGAGED:
            self._transition(EngagementState.DISENGAGED, reason or "disengage requested", "disengages")
        return True

    def degrade(self, reason: str) -> None:
        """Start the minimum-risk stop: ENGAGED -> DEGRADED. Elsewhere only counted."""
        if self._state is EngagementState.ENGAGED:
            self._transition(EngagementState.DEGRADED, reason or "degrade requested", "degrades")
        else:
            self._counters["degrade_ignored"] += 1

    def steer_stop(self, angle: float | None) -> None:
        """The steering target of the minimum-risk stop (rad; None or non-finite: hold the angle).
        Used only while DEGRADED; every degrade starts from holding, until a target is given."""
        self._stop_steer = _as_finite(angle) if angle is not None else None

    def step(self, request: ActuatorRequest | None, elapsed: float | None = None) -> EnvelopeOutput:
        """One tick: apply ``request`` (or hold, when None) according to the state; the CAN output.

        ``elapsed``: s since the previous output, clamped to ``[0, period]`` (non-finite: 0, no
        change); None: one period. The rate limits and the ramps scale with it."""
        self._counters["ticks"] += 1
        frac = self._fraction(elapsed)
        if self._state is EngagementState.ENGAGED:
            self._step_engaged(request, frac)
        elif request is not None:
            self._counters["ignored_requests"] += 1
        # ENGAGED has been handled (and may have degraded on this very tick); the others follow.
        if self._state is EngagementState.DEGRADED:
            target = self._stop_steer
            if target is not None and not self._engage_edge:
                step = self._steer_step_at(self._speed) * frac
                capped = self._speed_capped(self._clamp_steer(target), self._speed)
                steered = self._rate_limit(capped, self._steer, -step, step, "rate_limited_steer")
                if steered != self._steer:
                    self._counters["stop_steered"] += 1
                self._steer = steered
            self._speed = max(0.0, self._speed - self._stop_step * frac)
            if self._speed == 0.0:
                self._transition(EngagementState.SAFE_STOP, f"standstill ({self._reason})", "safe_stops")
        elif self._state is EngagementState.SAFE_STOP:
            self._speed = 0.0
        elif self._state is EngagementState.DISENGAGED:
            self._speed = max(0.0, self._speed - self._decel_step * frac)
        self._engage_edge = False
        return EnvelopeOutput(
            enable=self._state is not EngagementState.DISENGAGED,
            steer_angle=self._steer,
            speed=self._speed,
            state=self._state,
            reason=self._reason,
        )

    def _fraction(self, elapsed: float | None) -> float:
        """The share of a full tick's rate limits that ``elapsed`` allows, in [0, 1]."""
        if elapsed is None:
            return 1.0
        dt = _as_finite(elapsed)
        if dt is None:
            return 0.0
        return min(1.0, max(0.0, dt / self._period))

    def _step_engaged(self, request: ActuatorRequest | None, frac: float) -> None:
        if request is None:
            self._counters["held_no_request"] += 1
            return
        steer = _as_finite(request.steer_angle)
        speed = _as_finite(request.speed)
        if steer is None or speed is None:
            self._counters["rejected_nonfinite"] += 1
            self.degrade(f"non-finite request (steer_angle={request.steer_angle!r}, speed={request.speed!r})")
            return
        if self._engage_edge:
            return  # the first output after an engage is the measured state itself
        target_speed = self._clamp_speed(speed)
        last_speed = self._speed
        self._speed = self._rate_limit(
            target_speed, last_speed, -self._decel_step * frac, self._accel_step * frac, "rate_limited_speed"
        )
        v = max(last_speed, self._speed)  # m/s: the faster end of this tick
        target_steer = self._speed_capped(self._clamp_steer(steer), v)
        steer_step = self._steer_step_at(v) * frac
        self._steer = self._rate_limit(target_steer, self._steer, -steer_step, steer_step, "rate_limited_steer")

    def _rate_limit(self, target: float, last: float, down: float, up: float, counter: str) -> float:
        """``target`` if within ``[last + down, last + up]``, else the nearer bound.

        The result always lies between ``last`` and ``target`` (the min/max guards against
        ``last + up`` rounding past the target), so it is inside the limits when both are.
        """
        delta = target - last
        if down <= delta <= up:
            return target
        self._counters[counter] += 1
        return min(last + up, target) if delta > up else max(last + down, target)

    def _clamp_steer(self, steer: float) -> float:
        clamped = _clamp(steer, -self._params.max_steer, self._params.max_steer)
        if clamped != steer:
            self._counters["clamped_steer"] += 1
        return clamped

    def _speed_capped(self, steer: float, speed: float) -> float:
        """`steer` within the lateral-acceleration cap at `speed` (m/s) (vehicle.steer_caps: the lock
        where there is none, and `steer` is already within the lock)."""
        p = self._params
        cap = angle_cap(speed, p.max_steer, p.wheelbase, self._lat_accel)
        if abs(steer) <= cap:
            return steer
        self._counters["speed_limited_steer"] += 1
        return math.copysign(cap, steer)

    def _steer_step_at(self, speed: float) -> float:
        """The largest steering change of a full tick at `speed` (m/s): the rate limit, or the
        lateral-jerk cap's where that is lower (vehicle.steer_caps), rad."""
        p = self._params
        return rate_cap(speed, p.max_steer_rate, p.wheelbase, self._lat_jerk) * self._period

    def _clamp_speed(self, speed: float) -> float:
        clamped = _clamp(speed, 0.0, self._params.max_speed) + 0.0  # + 0.0 turns -0.0 into 0.0
        if clamped != speed:
            self._counters["clamped_speed"] += 1
        return clamped

    def _transition(self, state: EngagementState, reason: str, counter: str) -> None:
        if state is EngagementState.DEGRADED:
            self._stop_steer = None  # a new stop holds until the daemon gives its target
        self._state = state
        self._reason = reason
        self._counters[counter] += 1
