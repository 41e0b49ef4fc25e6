"""Hostile inputs for the security tests: frames from a node that should not be there, a policy
with a fault switch, and the checks the tests share (standstill, the commands on the wire)."""

from __future__ import annotations

import dataclasses
import math
import threading
from typing import Any

import can

from bridge.can.safety import EngagementState
from control.policies.interface import (
    ControlOutput,
    DrivingPolicy,
    Image,
    PerceptionOutput,
    RouteView,
    VehicleState,
)
from tests.bridge.daemon.harness import Drive
from vehicle.can_db import FrameEncoder, frame_spec

HANG_BOUND_S = 10.0  # s, a hung control step returns after this at the latest (the test's bound)
# m/s: standing, as far as a test waits for it (an ACTIVE powertrain's 0.6 s lag approaches 0 only
# asymptotically: from 3 m/s it takes ~2.5 s to this, ~4 s to the DBC's 0.01 m/s resolution)
STANDSTILL_MPS = 0.05


class Intruder:
    """A second node on a virtual channel: sends validly protected frames of any DBC message."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self._encoders: dict[str, FrameEncoder] = {}

    def send(self, name: str, signals: dict[str, float | int]) -> bytes:
        """One frame of message `name` with its own alive counter and a valid CRC; its payload."""
        encoder = self._encoders.setdefault(name, FrameEncoder(frame_spec(name)))
        data = encoder.encode(signals)
        self.bus.send(can.Message(arbitration_id=encoder.spec.frame_id, data=data, is_extended_id=False))
        return data

    def close(self) -> None:
        self.bus.shutdown()


class FaultyPolicy:
    """A real policy whose control outputs a switch turns hostile: `nan` makes steer and speed
    NaN, `hang` blocks `control` until `release` (at most HANG_BOUND_S). Perception is the inner
    policy's."""

    def __init__(self, inner: DrivingPolicy) -> None:
        self.inner = inner
        self.name = inner.name
        self.params = inner.params
        self.nan = False
        self.hang = False
        self.hang_perception = False  # perceive blocks (a wedged network) until `release`
        self.hung = threading.Event()  # set while a control call is blocked
        self._release = threading.Event()

    def __getattr__(self, item: str) -> Any:  # skip, decode_scale, reset
        return getattr(self.inner, item)

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        if self.hang_perception:
            self._release.wait(HANG_BOUND_S)
        return self.inner.perceive(image, frame_stamp, state, route)

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        if self.hang:
            self.hung.set()
            self._release.wait(HANG_BOUND_S)
            self.hung.clear()
        out = self.inner.control(state, route, perception)
        if self.nan:
            return dataclasses.replace(out, steer=math.nan, speed=math.nan)
        return out

    def release(self) -> None:
        self.hang = self.hang_perception = False
        self._release.set()


def at_standstill(d: Drive) -> bool:
    """The envelope's SAFE_STOP and the simulated car standing."""
    return d.daemon.bridge.state is EngagementState.SAFE_STOP and d.sim.ecu_service.powertrain.speed <= STANDSTILL_MPS


def enabled_since(d: Drive, since: float) -> list[bool]:
    """The Enable bit of every steering command the ECUs saw since `since` (time.monotonic())."""
    return [c.enable for c in d.tap.steering if c.time >= since]
