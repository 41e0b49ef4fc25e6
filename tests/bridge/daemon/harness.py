"""A simulated vehicle and the daemon in one test, over real loopback Zenoh and a python-can
virtual bus, plus a CAN tap that decodes every command frame the ECUs receive."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import can
import torch

from bridge.can.safety import EngagementState
from bridge.daemon.daemon import Daemon
from bridge.sim.demo import demo_settings, demo_sim
from bridge.sim.service import SimService
from bridge.zenoh.session import free_loopback_port
from control.mpc.settings import MpcSettings
from control.policies.factory import DEFAULT_LVD_WEIGHTS, build_policy
from control.policies.interface import DrivingPolicy
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.inference import LvdPerception
from perception.lvd_net import LvdNet, LvdNetConfig
from vehicle.can_db import LONGITUDINAL_COMMAND, STEERING_COMMAND, FrameDecoder, frame_spec
from vehicle.e2e import E2EStatus
from vehicle.params import VehicleParams
from vehicle.sim.routes import params_for

_counter = itertools.count()

# the machine running the tests is shared and slow: only a collapse of the input rates counts
TEST_OVERRIDES = ("health.min_rate_fraction=0.2", "health.camera_stale_frames=10")


@dataclass
class Command:
    time: float  # s, time.monotonic() at reception
    enable: bool
    steer: float  # rad
    speed: float  # m/s


@dataclass
class CanTap(can.Listener):
    """Decodes the command frames seen on the bus (what the ECUs receive)."""

    steering: list[Command] = field(default_factory=list)
    longitudinal: list[Command] = field(default_factory=list)
    rejected: int = 0

    def __post_init__(self) -> None:
        self._steer = FrameDecoder(frame_spec(STEERING_COMMAND))
        self._long = FrameDecoder(frame_spec(LONGITUDINAL_COMMAND))

    def _bad(self, status: E2EStatus) -> bool:
        """A corrupt or repeated frame is a defect of the sender; a counter jump after a bus outage
        (WRONG_SEQUENCE, then resynchronised) is not."""
        if status in (E2EStatus.WRONG_CRC, E2EStatus.REPEATED):
            self.rejected += 1
            return True
        return False

    def on_message_received(self, msg: can.Message) -> None:
        now = time.monotonic()
        if msg.arbitration_id == self._steer.spec.frame_id:
            d = self._steer.decode(bytes(msg.data))
            if self._bad(d.status) or not d.status.accepted:
                return
            s = d.signals
            self.steering.append(Command(now, bool(s["Enable"]), float(s["SteeringAngleCmd"]), 0.0))
        elif msg.arbitration_id == self._long.spec.frame_id:
            d = self._long.decode(bytes(msg.data))
            if self._bad(d.status) or not d.status.accepted:
                return
            s = d.signals
            self.longitudinal.append(Command(now, bool(s["Enable"]), 0.0, float(s["TargetSpeed"])))


def random_lvd_policy(params: VehicleParams, mpc: MpcSettings | None = None, seed: int = 0) -> LvdNmpcPolicy:
    """LVD-NMPC on the shipped weights when they exist, else on a seeded untrained network
    (the fault tests exercise the daemon, not the driving)."""
    if DEFAULT_LVD_WEIGHTS.exists():
        policy = build_policy("lvd-nmpc", params, mpc_settings=mpc).policy
        assert isinstance(policy, LvdNmpcPolicy)
        return policy
    torch.manual_seed(seed)
    net = LvdNet(LvdNetConfig()).eval()
    return LvdNmpcPolicy(params, LvdPerception(net, None, params, num_threads=1), mpc)


@dataclass
class Drive:
    sim: SimService
    daemon: Daemon
    tap: CanTap
    params: VehicleParams
    channel: str
    endpoint: str

    async def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                status = self.daemon.status()
                raise AssertionError(
                    f"timed out after {timeout} s waiting for {what}; state {status.state}, "
                    f"reasons {status.reasons}, counters {status.counters}"
                )
            await asyncio.sleep(0.05)

    async def wait_engaged(self, timeout: float = 30.0) -> None:
        await self.wait_for(lambda: self.daemon.bridge.state is EngagementState.ENGAGED, timeout, "engaged")

    async def wait_stopping(self, timeout: float = 10.0) -> None:
        await self.wait_for(
            lambda: self.daemon.bridge.state in (EngagementState.DEGRADED, EngagementState.SAFE_STOP),
            timeout,
            "the minimum-risk stop",
        )


@contextlib.asynccontextmanager
async def drive(
    tmp_path: Path,
    *,
    route: str = "straight",
    seed: int = 1_000_003,
    policy: DrivingPolicy | None = None,
    policy_name: str = "lvd-nmpc",
    overrides: tuple[str, ...] = (),
    camera_hz: float = 20.0,
    engage_mode: Literal["auto", "manual"] = "auto",
) -> AsyncIterator[Drive]:
    """The demo's daemon engages at start-up; with `engage_mode="manual"` only on a request."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    channel = f"lvd-test-{os.getpid()}-{next(_counter)}"
    params = params_for(route)
    settings = demo_settings(policy_name, route, endpoint, channel, tmp_path, TEST_OVERRIDES + overrides)
    settings = settings.model_copy(update={"engage": settings.engage.model_copy(update={"mode": engage_mode})})
    if policy is None:
        if policy_name == "lvd-nmpc":
            policy = random_lvd_policy(params, settings.mpc)
        else:
            policy = build_policy(policy_name, params, mpc_settings=settings.mpc, dwa_settings=settings.dwa).policy
    sim = demo_sim(settings, route, seed, endpoint, channel, camera_hz)
    tap = CanTap()
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    notifier = can.Notifier(bus, [tap], timeout=0.05)
    daemon = Daemon(settings, policy, params)
    try:
        async with sim, daemon:
            yield Drive(sim, daemon, tap, params, channel, endpoint)
    finally:
        notifier.stop()
        bus.shutdown()


def check_envelope(tap: CanTap, params: VehicleParams, period: float = 0.01) -> None:
    """Every command the ECUs saw is finite, within the limits and the steering rate limit."""
    assert tap.steering, "no steering command frames were seen"
    assert tap.rejected == 0
    prev: Command | None = None
    for cmd in tap.steering:
        assert math.isfinite(cmd.steer)
        assert abs(cmd.steer) <= params.max_steer + 1e-3
        if prev is not None and not (cmd.enable and not prev.enable):
            # (an engage edge starts from the measured angle, where the ECU is, not from the
            # disengaged stream's held value: that is no jump for the actuator.)
            # the envelope limits the change per tick; frames sent into a dead bus (a CAN outage)
            # never reach the tap, so the ticks between two seen frames count from their spacing.
            # The DBC's resolution rounds each value.
            ticks = max(1, round((cmd.time - prev.time) / period))
            assert abs(cmd.steer - prev.steer) <= params.max_steer_rate * period * ticks + 2e-3, (prev, cmd)
        prev = cmd
    for cmd in tap.longitudinal:
        assert math.isfinite(cmd.speed)
        assert -1e-6 <= cmd.speed <= params.max_speed + 1e-2
