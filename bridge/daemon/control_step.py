"""One control step and its command handed to the CAN sender (`ControlStep`).

Execution context: the control thread `lvd-control` (a one-thread pool, `ControlStep.pool`). The
periodic steps (submitted from the loop) and the vision-triggered ones (submitted from the
perception thread) queue for that one thread, which runs them one at a time. The step's inputs
come with the submission; what it returns goes back through the step's future.

It owns the newest vision output a step used (`_controlled`: this thread only) and hands its
command to the CAN sender thread (`bridge.request`, replaced whole, and `sender.kick`) with the
command's latency record before it (`CanTicks.pending`). It reads `vision_done` (`Shared`, the
loop writes it) and `CanTicks.last_frame_stamp` (`Shared`, the CAN sender thread writes it).
It touches no counter, the health monitor or the log: the loop's bookkeeping does, from the
returned `Step`, in the order of `Step.seq` (the order the policy ran, which a re-run repeats).
It marks when the running step began (`busy_since`, `Shared`), so the loop's supervision sees a
step that never returns.
"""

from __future__ import annotations

import concurrent.futures
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from bridge.can.safety import ActuatorRequest
from bridge.daemon.core import Core
from bridge.daemon.latency import CanTicks, Pending
from bridge.runtime.handoff import Handoff, Shared
from control.policies.interface import ControlOutput, PerceptionOutput, RouteView, VehicleState


@dataclass(frozen=True)
class Step:
    """A control step's output and what it was computed from."""

    out: ControlOutput
    state: VehicleState
    perception: PerceptionOutput | None
    mpc_done: float  # time.time() when the command was ready
    seq: int = 0  # the steps' order on the control thread: the order of their plans
    non_finite: bool = False  # a non-finite command: none was sent (the loop counts it)


class ControlStep:
    """`policy.control` on the control thread, its request handed to the CAN sender at once."""

    def __init__(self, core: Core, ticks: CanTicks) -> None:
        self._core = core
        self._ticks = ticks
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="lvd-control")
        self._controlled: PerceptionOutput | None = None  # the newest vision output a step used
        self._seq = 0  # the next step's sequence number (this thread only)
        # loop -> this thread: time.time() when the newest fresh vision output was ready
        self.vision_done: Shared[float] = Shared("vision done", 0.0)
        # perception thread -> the loop's control task: the last vision-triggered step submitted
        self.vision_step: Handoff[concurrent.futures.Future[Step]] = Handoff("vision step")
        # this thread -> the loop's supervision: time.monotonic() when the running step began (None: idle)
        self.busy_since: Shared[float | None] = Shared("control busy since", None)

    def vision_busy(self) -> bool:
        """The last vision-triggered step is still queued or running."""
        previous = self.vision_step.peek()
        return previous is not None and not previous.done()

    def submit_vision(
        self, state: VehicleState, route: RouteView, perception: PerceptionOutput, vision_done: float
    ) -> concurrent.futures.Future[Step]:
        """Perception thread: queue a vision-triggered step and record it in `vision_step`
        (RuntimeError once the pool is shut down: the daemon is closing)."""
        step = self.pool.submit(self, state, route, perception, vision_done)
        self.vision_step.put(step)
        return step

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)

    def __call__(
        self,
        state: VehicleState,
        route: RouteView,
        perception: PerceptionOutput | None,
        vision_done: float | None = None,
    ) -> Step:
        """Control thread: one control step, and its command handed to the CAN sender at once (from
        this thread: a hop through the event loop costs milliseconds when the loop is busy)."""
        self.busy_since.set(time.monotonic())
        try:
            return self._step(state, route, perception, vision_done)
        finally:
            self.busy_since.set(None)

    def _step(
        self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None, vision_done: float | None
    ) -> Step:
        core = self._core
        newest = self._controlled
        if perception is None or (newest is not None and newest.frame_stamp > perception.frame_stamp):
            # a periodic step queued behind the step on a newer vision output: never send a command
            # from an older one after it
            perception = newest
        self._controlled = perception
        out = core.policy.control(state, route, perception)
        mpc_done = time.time()
        # numbered here, in the order the policy ran: the loop learns of the steps in another order
        # (a periodic step's future takes one more hop than a vision step's post) and keeps this one
        seq = self._seq
        self._seq += 1
        if not (math.isfinite(out.steer) and math.isfinite(out.speed)):
            # hold the output, and let the request age: K of these in a row degrade (the loop counts)
            core.bridge.hold()
            return Step(out, state, perception, mpc_done, seq, non_finite=True)
        request = ActuatorRequest(out.steer, out.speed)
        kick = False
        if perception is not None and perception.frame_stamp != self._ticks.last_frame_stamp.get():
            # the first command on this vision output; its pending record before the request (the
            # tick that sends it must find it), sent at once rather than up to 10 ms later
            seen = self.vision_done.get() if vision_done is None else vision_done
            self._ticks.pending.put(Pending(request, perception.frame_stamp, seen, mpc_done))
            kick = core.settings.can.event_send
        core.bridge.request(request)
        if kick:
            core.bridge.sender.kick()
        return Step(out, state, perception, mpc_done, seq)
