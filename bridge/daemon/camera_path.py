"""The camera path's perception-thread side: frame -> vision output -> (control step) -> CAN.

Execution context: the perception thread `lvd-perception` (a one-thread pool). Frames go from the
Zenoh callback thread straight to it (`frames`, a `LatestWorker`: the newest frame waiting wins,
the others are counted in `overwritten`), with no event-loop hop. For each frame it pairs the
frame with the odometry at its stamp and the route (`Inputs`, under their lock), perceives it
(in the perception child process, or with `policy.perceive` here), and on a fresh output submits
the control step on it straight to the control thread (`ControlStep.submit_vision`) when that is
idle, so the camera -> CAN path never waits for the loop and the next frame's perception overlaps
this frame's control. The loop's bookkeeping is posted in order (`LoopPosts`): the frame before
its result, the result only after its control step (the log keeps the frames' order). While
that step hangs, the later frames' posts wait behind it: after MAX_WAITING_POSTS of them, new
frames are dropped unperceived (`backlog_dropped`, counted with the overwritten ones) instead of
being kept, each with its data, until the step returns (memory grew by every frame of a hang).

It owns the perception child (`PerceptionProcess`: its pipe, and the restart of a dead child at
most every PROCESS_RESTART_S) and the policy's perception state when it runs in this process.
"""

from __future__ import annotations

import concurrent.futures
import math
import time
from concurrent.futures import ThreadPoolExecutor

from bridge.daemon.camera_loop import CameraBookkeeping, FrameDecodeError
from bridge.daemon.control_step import ControlStep, Step
from bridge.daemon.core import Core, log
from bridge.daemon.inputs import Inputs, vehicle_state
from bridge.daemon.perception_process import BadFrameError, PerceptionProcess, PerceptionProcessError
from bridge.runtime.handoff import Shared
from bridge.runtime.latest_worker import LatestWorker
from bridge.runtime.loop_posts import LoopPosts
from bridge.wire.messages import CameraFrame
from control.policies.interface import PerceptionOutput, RouteView, VehicleState, decode_camera_frame

PROCESS_RESTART_S = 2.0  # s between restarts of a dead perception process
MAX_WAITING_POSTS = 16  # posts waiting behind a control step that is not done (~8 frames)


class CameraPath:
    """Perceives each newest camera frame on the perception thread and triggers its control step."""

    def __init__(
        self,
        core: Core,
        inputs: Inputs,
        control: ControlStep,
        books: CameraBookkeeping,
        perception_process: PerceptionProcess | None = None,
    ) -> None:
        self._core = core
        self._inputs = inputs
        self._control = control
        self._books = books
        # the policy's perception stage in a child process (None: on this component's thread)
        self.perception_process = perception_process
        self._last_restart = 0.0  # time.monotonic() of the last restart of the child
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="lvd-perception")
        # camera frames: from the Zenoh thread straight to the perception thread, newest first
        self.frames: LatestWorker[CameraFrame] = LatestWorker(self.pool, self.frame_on_thread, "camera")
        # perception thread -> loop: the bookkeeping callbacks, in order
        self.posts = LoopPosts(books.guard)
        # perception thread -> the status: frames dropped while MAX_WAITING_POSTS posts wait
        self.backlog_dropped: Shared[int] = Shared("frames dropped behind a hung step", 0)

    def close(self) -> None:
        """Loop, at shutdown: refuse new frames, finish the one being perceived."""
        self.frames.close()
        self.pool.shutdown(wait=True, cancel_futures=True)

    def frame_on_thread(self, frame: CameraFrame) -> None:
        """Perception thread: one frame, perceived and (when fresh) controlled; the bookkeeping is
        posted to the loop (the frame before its result, so the log keeps that order)."""
        books = self._books
        if self.posts.waiting() >= MAX_WAITING_POSTS:  # behind a hung control step: not kept
            self.backlog_dropped.set(self.backlog_dropped.get() + 1)  # (this thread is the one writer)
            return
        odo, (_, route) = self._inputs.odometry_at(frame.stamp), self._inputs.latest()
        if odo is None or route is None:
            self.posts.post(books.frame_before_state, frame)
            return
        state = vehicle_state(odo, self._core.bridge.status)
        self.posts.post(books.frame_started, frame)
        try:
            out, done, step = self._perceive_and_control(frame, state, route)
        except Exception as exc:
            self.posts.post(books.frame_failed, frame, exc)
            return
        # the bookkeeping after the step (the loop's work would share the GIL with it); the next
        # frame's posts queue behind it, so the log keeps the frames' order
        self.posts.post(books.frame_perceived, frame, state, out, done, step, after=step)

    def _perceive_and_control(
        self, frame: CameraFrame, state: VehicleState, route: RouteView
    ) -> tuple[PerceptionOutput, float, concurrent.futures.Future[Step] | None]:
        """The frame's vision output and, when it is fresh and `rates.control_on_vision`, the
        control step on it, submitted to the control thread, which sends its command. Perception
        errors raise. The middle value: time.time() when the vision output was ready."""
        out = self._perceive(frame, state, route)
        done = time.time()
        if not (self._core.settings.rates.control_on_vision and out.fresh and math.isfinite(out.c + out.w)):
            return out, done, None
        odo, latest_route = self._inputs.latest()  # the newest, as the periodic step takes them
        if odo is None or latest_route is None or self._control.vision_busy():
            return out, done, None  # (control still busy with the last one: the control loop takes it)
        try:
            step = self._control.submit_vision(vehicle_state(odo, self._core.bridge.status), latest_route, out, done)
        except RuntimeError:  # the pool is shut down: the daemon is closing
            return out, done, None
        return out, done, step

    def _perceive(self, frame: CameraFrame, state: VehicleState, route: RouteView) -> PerceptionOutput:
        pp = self.perception_process
        if pp is not None:
            try:
                return pp.perceive(
                    frame.data, frame.encoding.value, frame.width, frame.height, frame.stamp, state, route
                )
            except BadFrameError as exc:
                raise FrameDecodeError(str(exc)) from exc
            except PerceptionProcessError:
                now = time.monotonic()
                if not pp.alive and now - self._last_restart > PROCESS_RESTART_S:
                    self._last_restart = now
                    log.warning("perception process died; restarting it")
                    pp.restart()
                raise
        policy = self._core.policy
        skipped = policy.skip(frame.stamp)
        if skipped is not None:
            return skipped
        try:
            image = decode_camera_frame(policy, frame.data, frame.encoding.value, frame.width, frame.height)
        except ValueError as exc:
            raise FrameDecodeError(str(exc)) from exc
        return policy.perceive(image, frame.stamp, state, route)
