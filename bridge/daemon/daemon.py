"""The vehicle daemon: Zenoh in, vision + MPC, CAN out, everything logged (`lvd run`).

    camera  --> [perception thread: JPEG decode, policy.perceive] -----------+
    odometry --> latest (+ short history)                                    |
    route    --> latest                                                      v
                         control (50 Hz, pulled forward by a new vision output):
                         health -> engage/degrade; policy.control on the control thread
                                   -> CanBridge.request -> 100 Hz sender thread (envelope, E2E) -> CAN
    CAN rx (ECU status) -> health;  everything -> LogWriter (its own thread);  1 Hz Status on Zenoh

`Daemon` only builds the components and connects them; each runs on one execution context
(docs/architecture.md, "Execution contexts of the daemon"):

- `inputs.Inputs` (loop): odometry and route tasks, the latest of each, the odometry history,
- `camera_path.CameraPath` (perception thread): frame -> vision output -> control step,
- `camera_loop.CameraBookkeeping` (loop): the camera path's bookkeeping, posted in order,
- `control_step.ControlStep` (control thread): `policy.control`, the request to the CAN sender,
- `control_loop.ControlLoop` (loop): the 50 Hz control task, each step's bookkeeping, `Plan`,
- `supervisor.Supervisor` (loop): health supervision, engage, minimum-risk stop, ECU re-arm,
- `latency.CanTicks` (CAN sender thread): the `/latency` record, the Enable=0 tick count,
- `status.StatusReport` (loop): the 1 Hz `Status`.

Threads share state only through named, typed hand-offs (`bridge.runtime.handoff`, `LatestWorker`,
`LoopPosts`, a future) or under a lock. Latest value wins everywhere: the perception thread takes
the newest camera frame when it is free (older ones are dropped and counted), the control task the
newest odometry and vision output. The event loop never runs inference or the MPC.

Safety: the daemon engages only on an explicit request (`lvd/<vehicle>/engage`, a command signed
by an operator key: `bridge.daemon.operator_commands`, docs/security.md), or once at start-up with
`engage.mode = "auto"` (the demo). While
engaged, any health problem (stale or invalid input, failing MPC, an ECU that stops answering or
reports a fault, a lost CAN bus) starts the safety envelope's minimum-risk stop (steering along the route,
deceleration <= the preset's stop_decel) and latches; re-engagement needs an explicit engage. No
non-finite or out-of-envelope command reaches CAN: the envelope clamps and rate-limits every tick.

Latency stages (time.time(), s): frame source stamp -> vision output (`vision`) -> MPC output
(`mpc`) -> the first CAN command frame carrying it (`can`); `camera_to_can` = CAN frame - frame stamp.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import math
import time
from collections.abc import Callable
from typing import Any

import can
import zenoh

from bridge.can.bus import open_bus
from bridge.can.can_bridge import CanBridge
from bridge.can.link import BusOpener
from bridge.can.safety import EngagementState
from bridge.daemon.camera_loop import CameraBookkeeping
from bridge.daemon.camera_path import CameraPath
from bridge.daemon.config import DaemonSettings, settings_json
from bridge.daemon.control_loop import ControlLoop
from bridge.daemon.control_step import ControlStep
from bridge.daemon.core import Core, input_monitors, log
from bridge.daemon.health import HealthMonitor
from bridge.daemon.inputs import Inputs
from bridge.daemon.latency import CanTicks, LatencyStats
from bridge.daemon.liveness import ControlLiveness
from bridge.daemon.log_retention import run_retention
from bridge.daemon.perception_process import PerceptionProcess
from bridge.daemon.status import StatusReport
from bridge.daemon.stop_steering import StopSteering
from bridge.daemon.supervisor import ENGAGE_SUFFIX, STANDSTILL_MPS, Supervisor
from bridge.record.live_view import LiveView
from bridge.record.log_writer import LogWriter
from bridge.record.scene_candidates import logged_candidates
from bridge.runtime.aio import TASK_CANCEL_TIMEOUT, cancel_and_wait
from bridge.runtime.gc_pauses import GcPauseMonitor, freeze_startup_heap
from bridge.runtime.service import AsyncService
from bridge.runtime.systemd_notify import notify_ready, notify_stopping, run_watchdog
from bridge.wire.messages import CameraFrame, Odometry, Plan, Route, Status
from bridge.zenoh.pubsub import LatestSubscriber, Publisher
from bridge.zenoh.session import open_session
from control.policies.interface import ControlOutput, DrivingPolicy, PerceptionOutput
from vehicle.params import VehicleParams


class Daemon(AsyncService):
    """The vehicle daemon; `async with Daemon(settings, policy, params): ...` runs it."""

    def __init__(
        self,
        settings: DaemonSettings,
        policy: DrivingPolicy,
        params: VehicleParams,
        *,
        can_opener: BusOpener = open_bus,
        weights_hash: str | None = None,
        on_control: Callable[[ControlOutput], None] | None = None,
        perception_process: PerceptionProcess | None = None,
    ) -> None:
        self.settings, self.policy, self.params, self.weights_hash = settings, policy, params, weights_hash
        bridge = CanBridge(settings.can, params, opener=can_opener)
        self.core = core = Core(settings, policy, params, bridge, input_monitors(settings))
        self._stop_steering = StopSteering(params)  # the minimum-risk stop's steering along the route
        self.gc_monitor = GcPauseMonitor()
        # the components, each on its own execution context (see the module docstring)
        self.can_ticks = CanTicks(core.latency)  # CAN sender thread
        self.inputs = Inputs(core)  # loop
        self.control_step = ControlStep(core, self.can_ticks)  # control thread
        # a request older than the control timeout degrades in the sender; a step running longer is hung
        control_timeout = settings.health.control_timeout_periods / settings.rates.control_hz  # s
        bridge.sender.max_request_age = control_timeout
        self.liveness = ControlLiveness(
            control_timeout, settings.health.control_invalid_steps, self.control_step.busy_since, bridge.sender
        )  # loop
        self.supervisor = Supervisor(
            core, self.can_ticks, has_vision=lambda: self.perception is not None, liveness=self.liveness
        )
        self.control = ControlLoop(
            core, self.inputs, self.control_step, self.supervisor, self.liveness, on_control
        )  # loop
        self.camera_books = CameraBookkeeping(core, self.control)  # loop
        self.camera = CameraPath(core, self.inputs, self.control_step, self.camera_books, perception_process)
        self.status_report = StatusReport(
            core, self.inputs, self.control, self.supervisor, self.gc_monitor, self._camera_unused
        )
        self.supervisor.on_command = self.status_report.publish  # confirm each command at once
        self._stack = contextlib.AsyncExitStack()
        self.live_view: LiveView | None = None  # foxglove.enabled: set at start-up
        self._engage_sub: Any = None  # zenoh.Subscriber (its callback: the supervisor's)
        self._tasks: list[asyncio.Task[Any]] = []
        self._stop_watchdog = asyncio.Event()
        self.closed = asyncio.Event()

    # -- what the daemon's users read (the CLI, the demo, the benchmarks, the tests) ----------

    @property
    def bridge(self) -> CanBridge:
        """The CAN side: envelope, sender, ECU status."""
        return self.core.bridge

    @property
    def health(self) -> HealthMonitor:
        return self.core.health

    @property
    def counters(self) -> collections.Counter[str]:
        """The daemon's event counters (the loop's)."""
        return self.core.counters

    @property
    def latency(self) -> LatencyStats:
        return self.core.latency

    @property
    def log(self) -> LogWriter | None:
        return self.core.log

    @property
    def reasons(self) -> list[str]:
        """Why degraded (last supervision)."""
        return self.supervisor.reasons

    @property
    def perception(self) -> PerceptionOutput | None:
        """The latest fresh vision output."""
        return self.control.perception

    @property
    def last_control(self) -> ControlOutput | None:
        return self.control.last_control

    @property
    def perception_process(self) -> PerceptionProcess | None:
        return self.camera.perception_process

    @property
    def on_control(self) -> Callable[[ControlOutput], None] | None:
        """Observer of every control step (the demo's status line)."""
        return self.control.on_control

    @on_control.setter
    def on_control(self, observer: Callable[[ControlOutput], None] | None) -> None:
        self.control.on_control = observer

    def status(self) -> Status:
        return self.status_report.status()

    def request_engage(self, engage: bool, why: str = "request") -> bool:
        """An explicit engage or disengage (on the loop)."""
        return self.supervisor.request_engage(engage, why)

    def event(self, level: str, source: str, text: str, **data: Any) -> None:
        self.core.event(level, source, text, **data)

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        core, s, stack, sr = self.core, self.settings, self._stack, self.status_report
        core.loop = self.camera.posts.loop = asyncio.get_running_loop()
        try:
            if s.foxglove.enabled:  # before the log: its writer mirrors every record to the view
                self.live_view = LiveView.open(
                    s.foxglove.endpoint,
                    allow_non_loopback=s.foxglove.allow_non_loopback,
                    nice=s.foxglove.nice,
                    idle=s.foxglove.idle,
                )
                stack.callback(self.live_view.close)  # after the log's close (LIFO): its last records go out
            if s.log.enabled:
                core.log = self.can_ticks.log = LogWriter(
                    s.log.directory,
                    s.log.run_name,
                    config=settings_json(s),
                    vehicle=self.params,
                    weights_hash=self.weights_hash,
                    compression=s.log.compression,
                    sync_interval_s=s.log.sync_interval_s,
                    sink=self.live_view,
                    candidates=logged_candidates(self.policy),
                )
                stack.push_async_callback(core.log.aclose)
            session = stack.enter_context(open_session(s.zenoh))
            h = s.health  # the inputs' size caps and stamp window
            sr.camera_sub = await stack.enter_async_context(
                LatestSubscriber(
                    session,
                    s.vehicle,
                    CameraFrame,
                    on_thread=self.camera.frames.put,
                    max_payload=h.max_camera_bytes,
                    max_lead_s=h.max_stamp_lead_s,
                )
            )
            sr.odometry_sub = await stack.enter_async_context(
                LatestSubscriber(
                    session, s.vehicle, Odometry, max_payload=h.max_odometry_bytes, max_lead_s=h.max_stamp_lead_s
                )
            )
            sr.route_sub = await stack.enter_async_context(
                LatestSubscriber(
                    session, s.vehicle, Route, on_thread=self.inputs.on_route, max_payload=h.max_route_bytes
                )
            )
            self.control.plan_pub = stack.enter_context(Publisher(session, s.vehicle, Plan))
            sr.pub = stack.enter_context(Publisher(session, s.vehicle, Status))
            self._engage_sub = session.declare_subscriber(
                f"lvd/{s.vehicle}/{ENGAGE_SUFFIX}", self.supervisor.on_engage_sample
            )
            if s.log.raw_can and core.log is not None:
                core.bridge.link.on_sent = self._log_can_tx
                core.bridge.on_frame = self._log_can_rx
            core.bridge.sender.on_tick = self.can_ticks.on_tick
            pp = self.perception_process
            if pp is not None:
                await asyncio.to_thread(pp.start)
                # closing joins the child (up to seconds): off the loop, which still serves the shutdown
                stack.push_async_callback(asyncio.to_thread, pp.close)
            # start-up is over and nothing is engaged yet: one full collection now, and none that
            # walks the start-up heap later (a 50-100 ms GIL pause starves the CAN sender)
            frozen = freeze_startup_heap()
            stack.callback(gc.unfreeze)
            self.gc_monitor.install()
            stack.callback(self.gc_monitor.remove)
            log.info("start-up heap frozen: %d objects (%.0f ms)", frozen.frozen, 1e3 * frozen.seconds)
            await core.bridge.start()
        except BaseException:
            await stack.aclose()
            raise
        assert sr.odometry_sub is not None and sr.route_sub is not None
        tasks = {
            "daemon:odometry": self.inputs.run_odometry(sr.odometry_sub),
            "daemon:control": self.control.run(),
            "daemon:supervise": self._run_supervision(),
            "daemon:status": sr.run(),
            "daemon:watchdog": run_watchdog(self._stop_watchdog, healthy=self._alive),
        }
        if core.log is not None and s.log.retain_bytes is not None:
            tasks["daemon:retention"] = run_retention(core, core.log.run_dir)
        self._tasks = [core.loop.create_task(coro, name=name) for name, coro in tasks.items()]
        for task in self._tasks:
            task.add_done_callback(self._task_done)
        self.event("info", "daemon", f"started: policy {self.policy.name}, {self.params.name}, CAN {s.can.describe()}")
        if not s.engage.operator_keys:
            self.event("info", "daemon", "no operator keys (engage.operator_keys): remote engage/disengage refused")
        counters_error = self.supervisor.gate.counters_error
        if counters_error is not None:
            self.event(
                "error",
                "daemon",
                f"operator command counters unreadable ({counters_error}): remote engage/disengage refused until "
                "the file is repaired or removed",
            )
        notify_ready(f"policy {self.policy.name}")

    async def stop_vehicle(self, reason: str, timeout: float) -> bool:
        """Before a shutdown: a car under control (engaged, or already stopping) runs the
        minimum-risk stop to standstill, at most `timeout` s (the shutdown then disengages it
        wherever it is). True when it stands (or was not under control)."""
        bridge = self.bridge
        if bridge.state is EngagementState.ENGAGED:
            self.event("warning", "daemon", f"{reason}: minimum-risk stop before shutting down")
            bridge.degrade(reason)
        if bridge.state is not EngagementState.DEGRADED and bridge.state is not EngagementState.SAFE_STOP:
            return True
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while loop.time() < deadline:
            powertrain = bridge.status.powertrain
            measured = powertrain.value if powertrain is not None else math.inf
            if bridge.state is EngagementState.SAFE_STOP and abs(measured) <= STANDSTILL_MPS:
                return True
            await asyncio.sleep(0.02)
        self.event("error", "daemon", f"{reason}: not at standstill after {timeout:g} s; disengaging anyway")
        return False

    async def close(self) -> None:
        """Commands to neutral, a final disengaged heartbeat, the log flushed and closed, Zenoh closed."""
        notify_stopping("shutting down")
        self.control.closing = True
        self._stop_watchdog.set()
        self.supervisor.close()
        stuck = await cancel_and_wait(self._tasks, TASK_CANCEL_TIMEOUT, "daemon tasks")
        self._tasks.clear()
        if stuck:  # a bug; the shutdown goes on, the vehicle must still get its neutral commands
            self.counters["task_stuck"] += len(stuck)
        self.event("info", "daemon", "shutting down: disengaging")
        await self.bridge.close()  # disengage + a last Enable=0 tick and heartbeat
        if self._engage_sub is not None:
            with contextlib.suppress(zenoh.ZError):
                self._engage_sub.undeclare()
            self._engage_sub = None
        self.camera.close()
        self.control_step.close()
        await self._stack.aclose()  # subscribers, publishers, session, then the log
        self.closed.set()

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:  # a bug: say so loudly, stop the vehicle, keep the rest running
            self.counters["task_crashed"] += 1
            log.error("task %s crashed: %r", task.get_name(), exc, exc_info=exc)
            self.event("error", "daemon", f"task {task.get_name()} crashed: {exc!r}")
            self.bridge.degrade(f"internal error in {task.get_name()}")

    async def _run_supervision(self) -> None:
        """Loop task `daemon:supervise`: supervision every control period, apart from the control
        steps (a step that never returns stops those; this goes on and notices it)."""
        period = 1.0 / self.settings.rates.control_hz
        while True:
            await asyncio.sleep(period)
            self.supervisor.watch()
            if self.bridge.state is EngagementState.DEGRADED:
                self.bridge.steer_stop(self._stop_angle())

    def _stop_angle(self) -> float | None:
        """The stop's steering along the route, from fresh odometry and the route (else None: hold)."""
        odo, route = self.inputs.latest()
        now = time.monotonic()
        health = self.core.health
        if odo is None or route is None or not health["odometry"].check(now).alive:
            return None
        return self._stop_steering.angle(odo.x, odo.y, odo.heading, odo.speed, route)

    def _camera_unused(self) -> int:
        """Frames the perception thread never perceived: overwritten unread, or dropped behind a hung step."""
        return self.camera.frames.overwritten + self.camera.backlog_dropped.get()

    def _alive(self) -> bool:
        """For the systemd watchdog: the 100 Hz sender thread is still ticking and the control path
        is not hung (a step running, or the control task silent, past the control timeout)."""
        times = self.bridge.sender.send_times
        now = time.monotonic()
        return bool(times) and now - times[-1] < 1.0 and self.liveness.alive(now)

    def _log_can_tx(self, frame: can.Message) -> None:
        """CAN sender thread: a frame that went out (python-can marks every Message rx by default)."""
        if self.core.log is not None:
            frame.is_rx = False
            self.core.log.write_can(frame)

    def _log_can_rx(self, frame: can.Message) -> None:
        """Loop: a frame received."""
        if self.core.log is not None:
            self.core.log.write_can(frame)
