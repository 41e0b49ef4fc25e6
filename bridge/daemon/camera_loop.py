"""The loop's bookkeeping of each camera frame, posted in order by the perception thread.

Execution context: the event loop, in callbacks that `CameraPath` posts through `LoopPosts` (in
the frames' order; a perceived frame's post waits for its control step). Each runs under
`guard`: a bug in one stops the vehicle, as a crashed task does. They feed the camera's health,
write the frame and its `/perception` record into the log (before the plan made from it: a re-run
reads them in that order), count perception errors (the fault after PERCEPTION_FAILURES in a row)
and give a fresh vision output to the control loop (`ControlLoop.on_vision`).

It owns the count of consecutive perception failures; the rest is the loop's shared state.
"""

from __future__ import annotations

import concurrent.futures
import math
import time
from collections.abc import Callable
from typing import Any

from bridge.daemon.control_loop import ControlLoop
from bridge.daemon.control_step import Step
from bridge.daemon.core import Core, log
from bridge.daemon.records import PERCEPTION_TOPIC, perception_record
from bridge.wire.messages import CameraFrame
from control.policies.interface import PerceptionOutput, VehicleState

PERCEPTION_FAILURES = 5  # consecutive perception errors before it counts as a fault
PERCEPTION_FAILING = "perception_failing"


class FrameDecodeError(ValueError):
    """A camera payload that passed the wire checks but is not a decodable image."""


class CameraBookkeeping:
    """The loop callbacks of the camera path."""

    def __init__(self, core: Core, control: ControlLoop) -> None:
        self._core = core
        self._control = control
        self._failures = 0  # consecutive perception failures

    def guard(self, callback: Callable[..., None], *args: Any) -> None:
        """A loop callback of the camera path: a bug in it stops the vehicle, as a crashed task does."""
        core = self._core
        try:
            callback(*args)
        except Exception as exc:
            core.counters["task_crashed"] += 1
            log.error("camera path: %s crashed: %r", callback.__name__, exc, exc_info=exc)
            core.event("error", "daemon", f"camera path {callback.__name__} crashed: {exc!r}")
            core.bridge.degrade("internal error in the camera path")

    def frame_before_state(self, frame: CameraFrame) -> None:
        """A frame that came before the first odometry or route: logged and counted, not perceived."""
        self.frame_started(frame)
        self._core.counters["camera.before_state"] += 1

    def frame_started(self, frame: CameraFrame) -> None:
        core = self._core
        core.health["camera"].on_message(time.monotonic())  # arrival rate (perception may skip frames)
        if core.settings.log.camera and core.log is not None:  # while perception runs, off its way
            core.log.write(frame)

    def frame_failed(self, frame: CameraFrame, exc: Exception) -> None:
        core = self._core
        if isinstance(exc, FrameDecodeError):
            core.health["camera"].on_invalid("undecodable")
            core.counters["camera.undecodable"] += 1
            core.event("warning", "camera", f"frame {frame.seq} rejected: {exc}")
        else:
            self._perception_failed(f"{type(exc).__name__}: {exc}")

    def frame_perceived(
        self,
        frame: CameraFrame,
        state: VehicleState,
        out: PerceptionOutput,
        done: float,
        step: concurrent.futures.Future[Step] | None,
    ) -> None:
        """A frame's vision output (ready at time.time() `done`) and its control step, if the
        perception thread submitted one (done: this callback was posted after it)."""
        core = self._core
        if not (math.isfinite(out.c) and math.isfinite(out.w)):
            self._perception_failed(f"non-finite output c={out.c} w={out.w}")
            return
        self._failures = 0
        core.health["vision"].on_message(time.monotonic())
        if core.log is not None:  # before the plan made from it: a re-run reads them in this order
            core.log.write_json(PERCEPTION_TOPIC, "lvd.Perception", perception_record(frame, state, out, done))
        if not out.fresh:  # a frame the network skipped (it runs at its trained rate) changes nothing
            core.counters["perception.skipped_frames"] += 1
            return
        core.latency.add("vision", done - frame.stamp)
        core.latency.add("perception_compute", out.compute_s)
        self._control.on_vision(out, done, step)

    def _perception_failed(self, why: str) -> None:
        core = self._core
        core.counters["perception.errors"] += 1
        self._failures += 1
        core.event("warning", "perception", why)
        if self._failures >= PERCEPTION_FAILURES:
            core.health.raise_fault(PERCEPTION_FAILING, time.monotonic(), why)
