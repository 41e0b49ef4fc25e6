"""The loop's side of control: the 50 Hz control task and the bookkeeping of every control step.

Execution context: the event loop. The task `daemon:control` (`run`) keeps the control deadline,
woken early by a fresh vision output (`on_vision`): it supervises, then submits a periodic step
to the control thread and awaits it. A vision-triggered step (submitted by the perception thread
straight to the control thread) comes back here through the camera path's ordered posts
(`on_vision`, once its step is done). `after_control` does each step's bookkeeping: counters,
latencies, faults, the `Plan` on Zenoh and in the log, `/mpc/solver`, the `on_control` observer.

It owns the latest vision output (`perception`), the last control output (`last_control`), the
plan sequence and the early wake-up. It writes `ControlStep.vision_done` (`Shared`, read by the
control thread) and reads `ControlStep.vision_step` (`Handoff`, written by the perception thread).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import time
from collections.abc import Callable

from bridge.can.safety import EngagementState
from bridge.daemon.control_step import ControlStep, Step
from bridge.daemon.core import Core, log
from bridge.daemon.health import CONTROL_INVALID, MPC_FAILING
from bridge.daemon.inputs import Inputs, vehicle_state
from bridge.daemon.liveness import ControlLiveness
from bridge.daemon.records import mpc_record, plan_message, state_sample
from bridge.daemon.supervisor import Supervisor
from bridge.record.log_format import SOLVER_TOPIC
from bridge.runtime.aio import wait_event
from bridge.runtime.in_order import InOrder
from bridge.wire.messages import Plan
from bridge.zenoh.pubsub import Publisher
from control.policies.interface import ControlOutput, PerceptionOutput

MAX_HELD = 8  # control steps (0.16 s at 50 Hz) held for an earlier one's bookkeeping; one races ahead by one


class ControlLoop:
    """The periodic control task and the loop's bookkeeping of each control step."""

    def __init__(
        self,
        core: Core,
        inputs: Inputs,
        step: ControlStep,
        supervisor: Supervisor,
        liveness: ControlLiveness,
        on_control: Callable[[ControlOutput], None] | None = None,
    ) -> None:
        self._core = core
        self._liveness = liveness  # marked each round of the task and with each step's outcome
        self._inputs = inputs
        self._step = step
        self._supervisor = supervisor
        self.on_control = on_control  # observer of every control step (the demo's status line)
        self.plan_pub: Publisher[Plan] | None = None  # set at start-up
        self.perception: PerceptionOutput | None = None  # the latest fresh vision output
        self.last_control: ControlOutput | None = None
        self.closing = False  # set by the daemon's close: no more bookkeeping of vision steps
        self._vision_event = asyncio.Event()  # a fresh vision output: run the step now
        self._vision_controlled = False  # the perception thread ran the vision-triggered step
        self._last_mpc_frame_stamp: float | None = None  # the frame of the last "mpc" latency sample
        self._in_order: InOrder[Step] = InOrder(MAX_HELD)  # the steps' bookkeeping in `Step.seq` order

    async def run(self) -> None:
        """Loop task `daemon:control`: a step every period, or at once on a fresh vision output."""
        loop = asyncio.get_running_loop()
        rates = self._core.settings.rates
        period = 1.0 / rates.control_hz
        on_vision = rates.control_on_vision
        deadline = loop.time() + period
        while True:
            self._liveness.task_round()
            if on_vision:
                await wait_event(self._vision_event, deadline - loop.time())
            else:
                await asyncio.sleep(max(0.0, deadline - loop.time()))
            early = on_vision and self._vision_event.is_set()
            self._vision_event.clear()
            now = loop.time()
            deadline = now + period if early or deadline < now else deadline + period
            if early and self._vision_controlled:  # the perception thread ran this step already
                self._vision_controlled = False
                continue
            if self._step.vision_busy():
                continue  # a vision-triggered step is on its way, newer than what this tick would use
            await self._periodic_step()

    async def _periodic_step(self) -> None:
        self._supervisor.supervise()
        odo, route = self._inputs.latest()
        perception = self.perception
        if odo is None or route is None:
            return
        state = vehicle_state(odo, self._core.bridge.status)
        loop = asyncio.get_running_loop()
        try:
            step = await loop.run_in_executor(self._step.pool, self._step, state, route, perception)
        except Exception as exc:  # a bug in a policy must not take the daemon down: stop the vehicle
            self._control_failed(exc)
            return
        self._after_control(step)

    def on_vision(self, out: PerceptionOutput, done: float, step: concurrent.futures.Future[Step] | None) -> None:
        """A fresh vision output (ready at time.time() `done`) and the step the perception thread
        ran on it, if any (done: the camera path posts this after it)."""
        self._step.vision_done.set(done)
        self.perception = out
        if step is not None:
            self._vision_controlled = True
            self._vision_step_done(step)
        self._vision_event.set()

    def _vision_step_done(self, fut: concurrent.futures.Future[Step]) -> None:
        """The bookkeeping of a vision-triggered step (its command is on CAN already)."""
        if fut.cancelled() or self.closing:
            return
        exc = fut.exception()
        if exc is not None:
            self._control_failed(exc)
            return
        self._supervisor.supervise()
        self._after_control(fut.result())

    def _control_failed(self, exc: BaseException) -> None:
        core = self._core
        core.counters["control.errors"] += 1
        core.health.raise_fault(MPC_FAILING, time.monotonic(), f"{type(exc).__name__}: {exc}")
        self._count_outcome(False, f"control step failed: {type(exc).__name__}: {exc}")
        core.event("error", "control", f"control step failed: {exc!r}")

    def _after_control(self, step: Step) -> None:
        """The bookkeeping of the control steps in the order the policy ran them (`Step.seq`): a
        policy keeps state from step to step (its last command, its chosen candidate), so the plans
        must be logged in that order for `lvd replay rerun` to repeat them. A periodic step's result
        reaches the loop one hop later than a vision step's post, so a step can arrive before the
        one it followed; it waits here for that one (at most `MAX_HELD` steps: one whose bookkeeping
        never comes, a bug, is skipped and counted rather than holding every later plan back)."""
        lost = self._in_order.lost
        due = self._in_order.push(step.seq, step)
        if self._in_order.lost > lost:
            self._core.counters["control.bookkeeping_lost"] += self._in_order.lost - lost
            log.warning("control steps never reached the loop's bookkeeping: skipped (before step %d)", step.seq)
        for each in due:
            self._book(each)

    def _book(self, step: Step) -> None:
        """The bookkeeping of one control step whose command is already on its way."""
        core = self._core
        out, perception = step.out, step.perception
        if step.non_finite:
            core.counters["control.non_finite"] += 1
        self._count_outcome(not step.non_finite, f"non-finite command (steer={out.steer!r}, speed={out.speed!r})")
        self.last_control = out
        core.counters["control.steps"] += 1
        core.latency.add("control_compute", out.compute_s)
        if perception is not None and perception.frame_stamp != self._last_mpc_frame_stamp:
            self._last_mpc_frame_stamp = perception.frame_stamp
            core.latency.add("mpc", step.mpc_done - perception.frame_stamp)
        if out.mpc is not None and out.mpc.fallback:
            core.counters["mpc.fallback"] += 1
        if out.stop_requested and perception is not None and core.bridge.state is EngagementState.ENGAGED:
            core.health.raise_fault(MPC_FAILING, time.monotonic(), out.note or "controller requested a stop")
        plan = self._plan_message(step)
        if plan is not None:
            if self.plan_pub is not None:
                self.plan_pub.publish(plan)
            if core.log is not None:
                core.log.write(plan)
                if out.mpc is not None:
                    core.log.write_json(SOLVER_TOPIC, "lvd.MpcStats", mpc_record(out))
        if self.on_control is not None:
            self.on_control(out)

    def _count_outcome(self, ok: bool, what: str) -> None:
        """K bad control outputs in a row are a fault (one is held; the request ages meanwhile)."""
        if self._liveness.on_step(ok, what):
            self._core.counters["control.invalid_in_row"] += 1
            self._core.health.raise_fault(CONTROL_INVALID, time.monotonic(), self._liveness.invalid() or what)

    def _plan_message(self, step: Step) -> Plan | None:
        sample = state_sample(step.state)
        try:
            # stamped when its command was ready: the plans' stamps follow the steps' order
            name = self._core.policy.name
            return plan_message(step.out, stamp=step.mpc_done, seq=step.seq, policy=name, state=sample)
        except ValueError as exc:
            self._core.counters["plan.invalid"] += 1
            log.warning("plan message not built: %s", exc)
            return None
