"""`lvd replay rerun`: a logged drive's inputs through the daemon's pipeline code, offline.

The daemon logs, for every camera frame it ran perception on, the vehicle state it paired with the
frame (`/perception`), and for every control step the state and the frame behind the vision output
it used (`/lvd/plan`). The re-run calls the same policy code (`control.policies`: the network, the
geometry, the MPC, DWA, PilotNet) with exactly those inputs in the same order: the perception
stage and the control stage in turn, in log order (they meet only through the vision outputs,
keyed by frame stamp), with no Zenoh, no CAN and no clock, so it is deterministic and runs faster
than real time. The outputs go to a new log with the same channels as the daemon's (`/lvd/plan`,
`/perception`, `/mpc/solver`, the Foxglove paths), stamps copied from the original so that
`lvd replay diff` compares them step for step.

What cannot be reproduced is said, never hidden: a control step that the live MPC abandoned on
its deadline (a timing decision) is counted in `RerunReport.deadline_fallbacks`; the re-run solves
it (the deadline is off here). The safety envelope and the CAN frames are not re-run: the commands
compared are the controller's requests (`Plan.steer_cmd`, `Plan.speed_cmd`).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.daemon import PERCEPTION_TOPIC, mpc_record, perception_record, plan_message
from bridge.daemon_config import DaemonSettings
from bridge.messages import CameraFrame, ImageEncoding, Plan, Route
from bridge.perception_process import PerceptionProcess, PerceptionSpec
from control.policies import DrivingPolicy, PerceptionOutput, RouteView, VehicleState
from control.policy_factory import build_policy
from perception.frames import decode_jpeg
from replay.log_format import SOLVER_TOPIC, lvd_topic
from replay.log_reader import read_log
from replay.log_writer import LogWriter
from vehicle.params import VehicleParams, preset

PLAN_TOPIC = lvd_topic(Plan)
CAMERA_TOPIC = lvd_topic(CameraFrame)
ROUTE_TOPIC = lvd_topic(Route)
_DONE = object()


class RerunError(ValueError):
    """The log cannot be re-run (not a daemon log, no plans, a policy that cannot be built)."""


@dataclass
class RerunReport:
    source: Path
    output: Path | None
    policy: str
    frames: int = 0  # perception steps re-run
    steps: int = 0  # control steps re-run
    missing_frames: int = 0  # /perception records whose camera frame is not in the log
    deadline_fallbacks: int = 0  # steps the live MPC gave up on its deadline (re-run solved them)
    log_duration_s: float = 0.0  # span of the re-run control steps in the log, s
    wall_s: float = 0.0  # time the re-run took, s
    weights_hash_logged: str | None = None
    weights_hash_used: str | None = None
    plans: list[Plan] = field(default_factory=list, repr=False)

    @property
    def speed_x(self) -> float:
        """How many times faster than real time."""
        return self.log_duration_s / self.wall_s if self.wall_s > 0 else math.inf


def _state(data: dict[str, Any]) -> VehicleState:
    return VehicleState(
        float(data["stamp"]),
        float(data["x"]),
        float(data["y"]),
        float(data["heading"]),
        float(data["speed"]),
        float(data.get("yaw_rate", 0.0)),
        float(data.get("steer", 0.0)),
    )


def _image(frame: CameraFrame) -> np.ndarray[Any, Any]:
    if frame.encoding is ImageEncoding.RGB8:
        return np.frombuffer(frame.data, dtype=np.uint8).reshape(frame.height, frame.width, 3)
    return decode_jpeg(frame.data)


def _route_view(route: Route) -> RouteView:
    return RouteView.from_points(route.route_id, np.array([(w.x, w.y) for w in route.waypoints]))


def logged_settings(config: dict[str, Any]) -> DaemonSettings:
    """The daemon configuration a log recorded (RerunError if it has none)."""
    if not config:
        raise RerunError("the log has no daemon configuration (not written by `lvd run` / `lvd demo`?)")
    return DaemonSettings.model_validate(config)


def build_for_log(
    settings: DaemonSettings, params: VehicleParams, policy: str | None, weights: Path | None
) -> tuple[DrivingPolicy, str | None]:
    name = policy or settings.policy
    mpc = settings.mpc.model_copy(update={"deadline_s": None})  # timing must not change the result
    built = build_policy(
        name,
        params,
        mpc_settings=mpc,
        dwa_settings=settings.dwa,
        lvd_weights=weights if weights is not None and name == "lvd-nmpc" else settings.models.lvd_weights,
        pilotnet_weights=weights if weights is not None and name == "pilotnet" else settings.models.pilotnet_weights,
        torch_threads=settings.models.torch_threads,
    )
    return built.policy, built.weights_hash


class _Outputs:
    """Vision outputs by frame stamp, filled by the perception thread, awaited by control."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._by_stamp: dict[float, PerceptionOutput | None] = {}
        self._done = False

    def put(self, stamp: float, out: PerceptionOutput | None) -> None:
        with self._cond:
            self._by_stamp[stamp] = out
            self._cond.notify_all()

    def finish(self) -> None:
        with self._cond:
            self._done = True
            self._cond.notify_all()

    def get(self, stamp: float) -> PerceptionOutput | None:
        with self._cond:
            while stamp not in self._by_stamp and not self._done:
                self._cond.wait()
            return self._by_stamp.get(stamp)


def rerun_log(
    source: str | Path,
    output: str | Path | None = None,
    *,
    policy: str | None = None,
    weights: Path | None = None,
    progress: Callable[[str], None] | None = None,
    pipelined: bool = False,
) -> RerunReport:
    """Re-run `source`; write the outputs under `output` (a log directory) unless None.

    `pipelined`: perception in a child process (`bridge.perception_process`, the daemon's) fed by
    a thread, the benchmark's peer: the outputs are the same, but a control step needs the vision
    output of the frame just before it, so the round trips outweigh the overlap (bench/rerun.py)."""
    src = Path(source)
    reader = read_log(src, topics=[PERCEPTION_TOPIC, PLAN_TOPIC, CAMERA_TOPIC, ROUTE_TOPIC])
    settings = logged_settings(reader.config)
    params = reader.vehicle or preset(settings.vehicle_preset)
    pol, used_hash = build_for_log(settings, params, policy, weights)
    report = RerunReport(src, None, pol.name, weights_hash_logged=reader.weights_hash, weights_hash_used=used_hash)
    writer = (
        LogWriter(
            output,
            f"rerun-{pol.name}",
            config=reader.config,
            vehicle=params,
            weights_hash=used_hash,
        )
        if output is not None
        else None
    )
    child: PerceptionProcess | None = None
    if pipelined:
        m = settings.models
        lvd_w = weights if weights is not None and pol.name == "lvd-nmpc" else m.lvd_weights
        pilot_w = weights if weights is not None and pol.name == "pilotnet" else m.pilotnet_weights
        child = PerceptionProcess(PerceptionSpec(pol.name, params, lvd_w, pilot_w, torch_threads=m.torch_threads))
        child.start()
    outputs = _Outputs()
    work: queue.Queue[Any] = queue.Queue(maxsize=64)  # (frame, state, route, record) for perception
    errors: list[BaseException] = []

    def perceive(item: tuple[CameraFrame, VehicleState, RouteView, dict[str, Any]]) -> None:
        frame, state, route, record = item
        try:
            if child is not None:  # the same policy code in a child process: no GIL shared with control
                f = frame
                out = child.perceive(f.data, f.encoding.value, f.width, f.height, f.stamp, state, route)
            else:
                out = pol.skip(frame.stamp) or pol.perceive(_image(frame), frame.stamp, state, route)
        except Exception:  # the daemon skipped such frames too: no output for this stamp
            outputs.put(frame.stamp, None)
            return
        outputs.put(frame.stamp, out)
        report.frames += 1
        if writer is not None:
            done = frame.stamp + float(record.get("latency_ms", 0.0)) / 1e3  # the live timing
            writer.write_json(PERCEPTION_TOPIC, "lvd.Perception", perception_record(frame, state, out, done))

    def perception_worker() -> None:
        try:
            while (item := work.get()) is not _DONE:
                perceive(item)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
        finally:
            outputs.finish()

    thread = threading.Thread(target=perception_worker, name="rerun-perception", daemon=True)
    t0 = time.perf_counter()
    if pipelined:
        thread.start()
    frames: dict[float, CameraFrame] = {}
    route: RouteView | None = None
    first: float | None = None
    last: float | None = None
    try:
        for record in reader:
            topic, value = record.topic, record.value
            if topic == CAMERA_TOPIC:
                frames[value.stamp] = value
                if len(frames) > 256:  # frames are consumed in order; keep a bounded window
                    frames.pop(next(iter(frames)))
            elif topic == ROUTE_TOPIC:
                route = _route_view(value)
            elif topic == PERCEPTION_TOPIC:
                stamp = float(value["frame_stamp"])
                frame = frames.pop(stamp, None)
                if frame is None or route is None:
                    report.missing_frames += 1
                    outputs.put(stamp, None)
                    continue
                item = (frame, _state(value["state"]), route, value)
                if pipelined:
                    work.put(item)
                else:
                    perceive(item)
            elif topic == PLAN_TOPIC:
                plan: Plan = value
                if plan.state is None or route is None or plan.policy not in ("", pol.name):
                    continue
                if plan.solver.status.startswith("deadline"):
                    report.deadline_fallbacks += 1
                perception = outputs.get(plan.frame_stamp) if plan.frame_stamp > 0 else None
                state = VehicleState(
                    plan.state.stamp,
                    plan.state.x,
                    plan.state.y,
                    plan.state.heading,
                    plan.state.speed,
                    plan.state.yaw_rate,
                    plan.state.steer,
                )
                out = pol.control(state, route, perception)
                new = plan_message(out, stamp=plan.stamp, seq=plan.seq, policy=pol.name, state=plan.state)
                report.plans.append(new)
                report.steps += 1
                first = plan.stamp if first is None else first
                last = plan.stamp
                if writer is not None:
                    writer.write(new)
                    if out.mpc is not None:
                        writer.write_json(SOLVER_TOPIC, "lvd.MpcStats", mpc_record(out))
                if progress is not None and report.steps % 500 == 0:
                    progress(f"rerun: {report.steps} control steps, {report.frames} frames")
    finally:
        if pipelined:
            work.put(_DONE)
            thread.join()
        if child is not None:
            child.close()
        outputs.finish()
        if writer is not None:
            writer.close()
            report.output = writer.run_dir
    if errors:
        raise RerunError(f"perception failed during the re-run: {errors[0]!r}") from errors[0]
    report.wall_s = time.perf_counter() - t0
    report.log_duration_s = (last - first) if first is not None and last is not None else 0.0
    if report.steps == 0:
        raise RerunError(f"{src}: no control steps to re-run (no /lvd/plan with its input state)")
    return report
