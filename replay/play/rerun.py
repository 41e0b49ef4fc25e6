"""`lvd replay rerun`: a logged drive's inputs through the daemon's pipeline code, offline.

The daemon logs, for every camera frame it ran perception on, the vehicle state it paired with the
frame (`/perception`), and for every control step the state and the frame behind the vision output
it used (`/lvd/plan`). The re-run calls the same policy code (`control.policies.interface`: the network, the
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
import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from bridge.daemon.config import DaemonSettings, perception_spec
from bridge.daemon.perception_process import START_TIMEOUT, PerceptionSpec
from bridge.daemon.policy_setup import build_from_settings
from bridge.daemon.records import PERCEPTION_TOPIC, mpc_record, plan_message
from bridge.record.log_format import SOLVER_TOPIC, lvd_topic
from bridge.record.log_writer import LogWriter
from bridge.record.scene_candidates import logged_candidates
from bridge.wire.messages import Plan
from control.policies.interface import DrivingPolicy, PerceptionOutput, RouteView, VehicleState
from replay.log.reader import read_log
from replay.play.rerun_perception import (
    CAMERA_TOPIC,
    INPUT_TOPICS,
    ROUTE_TOPIC,
    Emit,
    PerceptionStage,
    perceive_log,
    route_view,
)
from vehicle.params import VehicleParams, preset

PLAN_TOPIC = lvd_topic(Plan)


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
    wall_s: float = 0.0  # time the re-run took, s (without start_s)
    start_s: float = 0.0  # building the policy and starting the perception child, s
    weights_hash_logged: str | None = None
    weights_hash_used: str | None = None
    plans: list[Plan] = field(default_factory=list, repr=False)

    @property
    def speed_x(self) -> float:
        """How many times faster than real time."""
        return self.log_duration_s / self.wall_s if self.wall_s > 0 else math.inf


def logged_settings(config: dict[str, Any]) -> DaemonSettings:
    """The daemon configuration a log recorded (RerunError if it has none)."""
    if not config:
        raise RerunError("the log has no daemon configuration (not written by `lvd run` / `lvd demo`?)")
    models = config.get("models")
    if isinstance(models, dict):
        # recorded before a setting existed: the network always ran in float32 on full-size frames
        added = {key: False for key in ("int8_inference", "jpeg_dct_decode") if key not in models}
        if added:
            config = {**config, "models": {**models, **added}}
    return DaemonSettings.model_validate(config)


def rerun_settings(settings: DaemonSettings, policy: str | None, weights: Path | None) -> DaemonSettings:
    """The logged configuration as the re-run uses it: `policy` and `weights` (for that policy's
    network) instead of the logged ones, no MPC deadline (timing must not change the result), and
    perception in a child process available (the default mode's), at the parent's niceness."""
    name = policy or settings.policy
    # the weight files are checked against their sidecars; the child runs at the niceness of this process
    update: dict[str, Any] = {
        "perception_process": True,
        "perception_nice": None,
        "lvd_weights_sha256": None,
        "pilotnet_weights_sha256": None,
    }
    if weights is not None and name == "lvd-nmpc":
        update["lvd_weights"] = weights
    elif weights is not None and name == "pilotnet":
        update["pilotnet_weights"] = weights
    models = settings.models.model_copy(update=update)
    return settings.model_copy(
        update={"policy": name, "models": models, "mpc": settings.mpc.model_copy(update={"deadline_s": None})}
    )


def build_for_log(settings: DaemonSettings, params: VehicleParams) -> tuple[DrivingPolicy, str | None]:
    """The policy of `rerun_settings`' output, and the hash of the weights it loaded."""
    built = build_from_settings(settings, params)
    return built.policy, built.weights_hash


Mode = Literal["inline", "thread", "process"]
MODES: tuple[Mode, ...] = ("process", "thread", "inline")
READ_AHEAD = 200  # vision outputs the perception thread may hold ahead of the control steps


class _Outputs:
    """Vision outputs by frame stamp, filled in log order by the perception stage, awaited by the
    control stage; those older than the last one asked for are dropped (a plan's frame stamp never
    goes back), and the producer waits while it is `READ_AHEAD` outputs ahead."""

    def __init__(self, limit: int | None = None, *, blocking: bool = True) -> None:
        self._blocking = blocking  # False: one thread puts and gets, so a missing output never comes
        self._cond = threading.Condition()
        self._by_stamp: dict[float, PerceptionOutput | None] = {}
        self._limit = limit
        self._done = False

    def put(self, stamp: float, out: PerceptionOutput | None) -> None:
        with self._cond:
            while self._limit is not None and len(self._by_stamp) >= self._limit and not self._done:
                self._cond.wait()
            self._by_stamp[stamp] = out
            self._cond.notify_all()

    def finish(self) -> None:
        with self._cond:
            self._done = True
            self._cond.notify_all()

    @property
    def finished(self) -> bool:
        return self._done

    def get(self, stamp: float) -> PerceptionOutput | None:
        with self._cond:
            while self._blocking and stamp not in self._by_stamp and not self._done:
                self._cond.wait()
            old = [k for k in self._by_stamp if k < stamp]
            for k in old:
                del self._by_stamp[k]
            if old:
                self._cond.notify_all()
            return self._by_stamp.get(stamp)


def rerun_log(
    source: str | Path,
    output: str | Path | None = None,
    *,
    policy: str | None = None,
    weights: Path | None = None,
    progress: Callable[[str], None] | None = None,
    mode: Mode = "process",
) -> RerunReport:
    """Re-run `source`; write the outputs under `output` (a log directory) unless None.

    `mode`, where perception runs (the outputs are the same in each; bench/rerun.py compares them):
    - "process" (default): a child process that reads the log's frames itself and streams the
      vision outputs back, ahead of the control steps: perception and control on two cores, no
      round trip per frame, no GIL shared (the child builds the policy as the daemon's perception
      process does: the same code and arithmetic as a live drive);
    - "thread": the same reader in a thread of this process (no child to start, but it shares the
      GIL with the control steps: hardly faster than inline on two cores);
    - "inline": perception and control in turn, in log order, one thread.
    The time to build the policy and start the child (a torch import, 1-3 s) is `start_s`, not in
    `wall_s`."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, not {mode!r}")
    src = Path(source)
    t_start = time.perf_counter()
    head = read_log(src, topics=[])
    settings = rerun_settings(logged_settings(head.config), policy, weights)
    params = head.vehicle or preset(settings.vehicle_preset)
    pol, used_hash = build_for_log(settings, params)
    report = RerunReport(src, None, pol.name, weights_hash_logged=head.weights_hash, weights_hash_used=used_hash)
    writer = (
        LogWriter(
            output,
            f"rerun-{pol.name}",
            config=head.config,
            vehicle=params,
            weights_hash=used_hash,
            candidates=logged_candidates(pol),
        )
        if output is not None
        else None
    )
    # inline: put and get on one thread (a plan read before its frame's perception gets None)
    outputs = _Outputs(None, blocking=False) if mode == "inline" else _Outputs(READ_AHEAD)
    errors: list[BaseException] = []

    def emit(stamp: float, out: PerceptionOutput | None, record: dict[str, Any] | None) -> None:
        if writer is not None and record is not None:
            writer.write_json(PERCEPTION_TOPIC, "lvd.Perception", record)
        outputs.put(stamp, out)

    stage = PerceptionStage(pol, emit, records=writer is not None)
    child: _Child | None = None
    thread: threading.Thread | None = None
    try:
        if mode == "process":
            spec = perception_spec(settings, params)
            assert spec is not None  # rerun_settings turns the child process on
            child = _Child(src, spec, records=writer is not None)
            thread = threading.Thread(target=child.receive, args=(emit, report, errors, outputs), daemon=True)
        elif mode == "thread":
            thread = threading.Thread(target=_read_inputs, args=(src, stage, report, errors, outputs), daemon=True)
        topics = [PLAN_TOPIC, ROUTE_TOPIC] + ([] if thread is not None else [CAMERA_TOPIC, PERCEPTION_TOPIC])
        t0 = time.perf_counter()
        report.start_s = t0 - t_start
        if thread is not None:
            thread.start()
        route: RouteView | None = None
        first: float | None = None
        last: float | None = None
        for record in read_log(src, topics=topics):
            if record.topic == ROUTE_TOPIC:
                route = route_view(record.value)
            if record.topic != PLAN_TOPIC:
                if thread is None:
                    stage.feed(record.topic, record.value)
                continue
            plan: Plan = record.value
            if plan.state is None or route is None or plan.policy not in ("", pol.name):
                continue
            if plan.solver.status.startswith("deadline"):
                report.deadline_fallbacks += 1
            perception = outputs.get(plan.frame_stamp) if plan.frame_stamp > 0 else None
            if errors:
                break
            st = plan.state
            state = VehicleState(st.stamp, st.x, st.y, st.heading, st.speed, st.yaw_rate, st.steer)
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
        report.wall_s = time.perf_counter() - t0  # the re-run's work; stopping the child is not
    finally:
        outputs.finish()  # a control stage that ended early releases a waiting producer
        if child is not None and thread is not None:
            # the child's last message carries the frame counts: wait for it before closing the
            # pipe (on a loaded machine the child can still be reading when the plans are done)
            thread.join(DONE_TIMEOUT)
        if child is not None:
            child.close()
        if thread is not None:
            thread.join()
        if writer is not None:
            writer.close()
            report.output = writer.run_dir
    if thread is None:
        report.frames, report.missing_frames = stage.frames, stage.missing
    if errors:
        raise RerunError(f"perception failed during the re-run: {errors[0]}") from errors[0]
    report.log_duration_s = (last - first) if first is not None and last is not None else 0.0
    if report.steps == 0:
        raise RerunError(f"{src}: no control steps to re-run (no /lvd/plan with its input state)")
    return report


def _read_inputs(
    src: Path, stage: PerceptionStage, report: RerunReport, errors: list[BaseException], outputs: _Outputs
) -> None:
    """Thread mode: the log's frames read and perceived by a reader of their own."""
    try:
        for record in read_log(src, topics=list(INPUT_TOPICS)):
            stage.feed(record.topic, record.value)
    except BaseException as exc:  # reported by the caller
        errors.append(exc)
    finally:
        report.frames, report.missing_frames = stage.frames, stage.missing
        outputs.finish()


DONE_TIMEOUT = 30.0  # s: how long the re-run waits for the perception child's last message


class _Child:
    """Process mode: `rerun_perception.perceive_log` in a spawned child, its outputs received by a
    thread of this process."""

    def __init__(self, src: Path, spec: PerceptionSpec, *, records: bool) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=perceive_log, args=(child_conn, str(src), spec, records), name="lvd-rerun-perception", daemon=True
        )
        self._proc.start()
        child_conn.close()
        if not self._conn.poll(START_TIMEOUT):
            self.close()
            raise RerunError(f"the perception process did not start within {START_TIMEOUT:.0f} s")
        try:
            reply = self._conn.recv()
        except EOFError:
            self.close()
            raise RerunError(f"the perception process exited at start-up (code {self._proc.exitcode})") from None
        if reply[0] != "ready":
            self.close()
            raise RerunError(f"the perception process failed to start: {reply[1]}")

    def receive(self, emit: Emit, report: RerunReport, errors: list[BaseException], outputs: _Outputs) -> None:
        try:
            while True:
                msg = self._conn.recv()
                if msg[0] == "out":
                    emit(msg[1], msg[2], msg[3])
                elif msg[0] == "done":
                    report.frames, report.missing_frames = msg[1], msg[2]
                    return
                else:
                    errors.append(RerunError(f"the perception process failed: {msg[1]}"))
                    return
        except (EOFError, OSError, TypeError) as exc:  # TypeError: the pipe closed under a recv
            if not outputs.finished:  # not a re-run that stopped early and closed the pipe
                errors.append(RerunError(f"the perception process died (code {self._proc.exitcode}): {exc!r}"))
        finally:
            outputs.finish()

    def close(self) -> None:
        self._conn.close()
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
