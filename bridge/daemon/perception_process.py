"""A policy's perception stage in a child process of its own.

In one process the network's Python glue between torch ops competes for the GIL with the event
loop, the 100 Hz CAN thread, the MPC thread, the log writer and (in the demo) the simulator: on two
cores a 6 ms inference took 25 ms p50 in the daemon (bench/latency.py). In a child process it
keeps its own interpreter. The policy's two stages keep separate state (the augmented memory and
the detector live in `perceive`, the MPC, DWA's obstacle memory and PilotNet's steering in
`control`), so the child runs `perceive` of its own copy of the policy, built from the same weight
files, and the daemon runs `control` of its copy: the outputs are the same as in one process.

Messages over a `multiprocessing` pipe (spawn context): the JPEG bytes (or raw rgb8), the frame
stamp, the state and, when it changed, the route. A child that dies or answers with an error is
reported as a perception failure; `PerceptionProcess.restart` starts a fresh one.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.runtime.gc_pauses import freeze_startup_heap
from control.policies.interface import DrivingPolicy, PerceptionOutput, RouteView, VehicleState
from vehicle.params import VehicleParams

log = logging.getLogger(__name__)

START_TIMEOUT = 120.0  # s for the child to import torch and load the weights
REPLY_TIMEOUT = 5.0  # s for one frame; a hung child counts as failed


class PerceptionProcessError(RuntimeError):
    """The child failed to start, died, or could not process a frame; the message says why."""


@dataclass(frozen=True)
class PerceptionSpec:
    """How to build the policy in the child (everything picklable)."""

    policy: str
    params: VehicleParams
    lvd_weights: Path
    pilotnet_weights: Path
    lvd_sha256: str | None = None
    pilotnet_sha256: str | None = None
    torch_threads: int = 1
    extra: dict[str, Any] = field(default_factory=dict)
    nice: int | None = None  # the child's niceness where permitted (lower: favoured for a core)
    int8: bool = True  # the LVD network's large layers in int8 (build_policy's `int8`)
    dct_decode: bool = True  # JPEG frames decoded at the network's scale (build_policy's `dct_decode`)
    detector_check: bool = False  # LVD-NMPC's detector check (build_policy's `lvd_detector`)


def build_in_child(spec: PerceptionSpec) -> DrivingPolicy:
    """The policy of `spec`, built in a perception child (OpenCV held to one thread: the child has
    one core's worth of work and the daemon the other)."""
    import cv2

    cv2.setNumThreads(1)
    from control.policies.factory import build_policy

    return build_policy(
        spec.policy,
        spec.params,
        lvd_weights=spec.lvd_weights,
        pilotnet_weights=spec.pilotnet_weights,
        lvd_sha256=spec.lvd_sha256,
        pilotnet_sha256=spec.pilotnet_sha256,
        torch_threads=spec.torch_threads,
        int8=spec.int8,
        dct_decode=spec.dct_decode,
        lvd_detector=spec.detector_check,
    ).policy


def _take_niceness(nice: int | None) -> None:
    if nice is None:
        return
    try:
        os.nice(nice - os.nice(0))
    except OSError:  # lowering it needs root or CAP_SYS_NICE: run at the inherited niceness
        log.info("perception process: niceness %d not permitted; running at %d", nice, os.nice(0))


def _child(conn: multiprocessing.connection.Connection, spec: PerceptionSpec) -> None:
    """The child's main loop: build the policy, then answer one request per frame."""
    try:
        from control.policies.interface import decode_camera_frame

        policy = build_in_child(spec)
        freeze_startup_heap()  # torch's import heap: no later collection walks it (pauses of 50+ ms)
        # after the start-up (torch's import and first allocations use every core): favoured then,
        # the child would starve the daemon's loop on a two-core computer
        _take_niceness(spec.nice)
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid()))
    route: RouteView | None = None
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        kind = request[0]
        if kind == "route":
            _, route_id, points, width, speed_limit = request
            route = RouteView.from_points(route_id, points, width, speed_limit)
            continue
        if kind == "reset":
            policy.reset()
            continue
        _, data, encoding, width, height, stamp, state = request
        try:
            if route is None:
                raise ValueError("no route yet")
            skipped = policy.skip(stamp)
            if skipped is not None:
                conn.send(("ok", skipped))
                continue
            out = policy.perceive(decode_camera_frame(policy, data, encoding, width, height), stamp, state, route)
            conn.send(("ok", out))
        except ValueError as exc:
            conn.send(("bad_frame", f"{type(exc).__name__}: {exc}"))
        except Exception as exc:  # reported to the daemon as a perception failure
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class BadFrameError(ValueError):
    """The child could not decode or use the frame."""


class PerceptionProcess:
    """The perception stage of a policy in a child process. `perceive` blocks (call it from a
    worker thread); one request at a time."""

    def __init__(self, spec: PerceptionSpec) -> None:
        self.spec = spec
        self.pid: int | None = None
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._route_sent: RouteView | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        """Start the child and wait until it loaded its network (PerceptionProcessError if not)."""
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_child, args=(child, self.spec), name="lvd-perception", daemon=True)
        proc.start()
        child.close()
        deadline = time.monotonic() + START_TIMEOUT
        while not parent.poll(0.2):
            if not proc.is_alive():
                raise PerceptionProcessError(f"the perception process exited at start-up (code {proc.exitcode})")
            if time.monotonic() > deadline:
                proc.kill()
                raise PerceptionProcessError(f"the perception process did not start within {START_TIMEOUT:.0f} s")
        kind, value = parent.recv()
        if kind != "ready":
            proc.join(5)
            raise PerceptionProcessError(f"the perception process failed to start: {value}")
        self._proc, self._conn, self.pid = proc, parent, int(value)
        self._route_sent = None

    def close(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        if conn is not None:
            with contextlib.suppress(OSError, ValueError):
                conn.send(None)
            conn.close()
        if proc is not None:
            proc.join(5)
            if proc.is_alive():
                proc.kill()
                proc.join(5)

    def restart(self) -> None:
        self.close()
        self.restarts += 1
        self.start()

    @property
    def alive(self) -> bool:
        return self._proc is not None and bool(self._proc.is_alive())

    def perceive(
        self, data: bytes, encoding: str, width: int, height: int, stamp: float, state: VehicleState, route: RouteView
    ) -> PerceptionOutput:
        with self._lock:
            conn = self._conn
            if conn is None or not self.alive:
                raise PerceptionProcessError("the perception process is not running")
            try:
                if route is not self._route_sent:
                    conn.send(("route", route.route_id, np.asarray(route.xy), route.width, route.speed_limit))
                    self._route_sent = route
                conn.send(("frame", data, encoding, width, height, stamp, state))
                if not conn.poll(REPLY_TIMEOUT):  # a late answer would desynchronise the pipe: kill it
                    self._proc.kill()
                    raise PerceptionProcessError(f"the perception process did not answer within {REPLY_TIMEOUT} s")
                kind, value = conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                raise PerceptionProcessError(f"the perception process died: {exc}") from exc
        if kind == "ok":
            out: PerceptionOutput = value
            return out
        if kind == "bad_frame":
            raise BadFrameError(str(value))
        raise PerceptionProcessError(str(value))
