"""Benchmark: cadence of the 100 Hz CAN command stream.

Peers, each sending SteeringCommand frames with a fresh E2E counter and CRC every 10 ms on a
python-can `virtual` bus, measured by a receiver on the same channel:
  ours     - our CommandSender (bridge/can/sender.py): its own PeriodicThread
  asyncio  - the same CommandSender ticked by an asyncio task (bridge.runtime.periodic.ticks) on the loop
  pycan    - python-can's `send_periodic` with a `modifier_callback` (its thread-based cyclic task)
Scenarios: an idle event loop; a busy one (a 3 ms blocking step every 20 ms on the loop, the
shape of a 50 Hz controller step); and the busy one with the GIL switch interval that `lvd`
sets (bridge.runtime.periodic.GIL_SWITCH_INTERVAL, 0.5 ms instead of CPython's 5 ms).
The design budget is p99 jitter <= 2 ms and no missed ticks.

Usage: .venv/bin/python bench/can_cadence.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import threading
import time
import uuid
from collections.abc import Callable

import can
import numpy as np

from bridge.can.bus import CanSettings
from bridge.can.link import CanLink
from bridge.can.safety import ActuatorRequest, SafetyEnvelope
from bridge.can.sender import CommandSender
from bridge.runtime.periodic import GIL_SWITCH_INTERVAL, ticks
from vehicle.can_db import STEERING_COMMAND, FrameEncoder, frame_spec
from vehicle.params import PASSENGER_CAR

PERIOD = 0.01  # s
BUSY_EVERY = 0.02  # s between blocking steps in the busy scenario
BUSY_FOR = 0.003  # s each blocking step holds the loop


def _burn(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


async def _busy_loop(stop: asyncio.Event) -> None:
    while not stop.is_set():
        await asyncio.sleep(BUSY_EVERY)
        _burn(BUSY_FOR)


class Receiver:
    """Collects the send timestamps of SteeringCommand frames on a channel (own thread)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.times: list[float] = []
        self.counters: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._id = frame_spec(STEERING_COMMAND).frame_id
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == self._id:
                self.times.append(msg.timestamp)
                self.counters.append(msg.data[1] & 0x0F)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


async def _sender(channel: str) -> CommandSender:
    link = CanLink(CanSettings(interface="virtual", channel=channel), lambda _msg: None)
    await link.start()
    envelope = SafetyEnvelope(PASSENGER_CAR, PERIOD)
    envelope.engage(0.0, 0.0)
    sender = CommandSender(link, envelope)
    sender.request = ActuatorRequest(steer_angle=0.01, speed=1.0)  # held: the bench's requests never age
    return sender


async def _run_ours(channel: str, seconds: float) -> None:
    sender = await _sender(channel)
    sender.start()
    await asyncio.sleep(seconds)
    await asyncio.to_thread(sender.stop)
    await sender.link.close()


async def _run_asyncio(channel: str, seconds: float) -> None:
    sender = await _sender(channel)

    async def tick_on_loop() -> None:
        async for now in ticks(PERIOD):
            sender.tick(now)

    task = asyncio.get_running_loop().create_task(tick_on_loop())
    await asyncio.sleep(seconds)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    await sender.link.close()


async def _run_pycan(channel: str, seconds: float) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    encoder = FrameEncoder(frame_spec(STEERING_COMMAND))

    def stamp(msg: can.Message) -> None:
        msg.data = bytearray(encoder.encode({"Enable": 1, "SteeringAngleCmd": 0.01}))

    first = can.Message(arbitration_id=encoder.spec.frame_id, data=bytes(8), is_extended_id=False)
    stamp(first)
    task = bus.send_periodic(first, PERIOD, modifier_callback=stamp)
    await asyncio.sleep(seconds)
    task.stop()
    bus.shutdown()


async def _scenario(runner: Callable[[str, float], object], busy: bool, seconds: float) -> dict[str, float]:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    receiver = Receiver(channel)
    stop = asyncio.Event()
    load = asyncio.get_running_loop().create_task(_busy_loop(stop)) if busy else None
    try:
        await runner(channel, seconds)  # type: ignore[misc]
    finally:
        stop.set()
        if load is not None:
            await load
        receiver.close()
    t = np.asarray(receiver.times)
    gaps = np.diff(t)
    jitter = np.abs(gaps - PERIOD) * 1e3
    expected = (t[-1] - t[0]) / PERIOD
    steps = np.diff(np.asarray(receiver.counters)) % 16
    return {
        "frames": float(len(t)),
        "missed": float(max(0.0, round(expected) - len(gaps))),
        "p50_ms": float(np.percentile(jitter, 50)),
        "p99_ms": float(np.percentile(jitter, 99)),
        "max_ms": float(np.max(jitter)),
        "bad_counter": float(np.sum(steps != 1)),
    }


async def main(seconds: float) -> None:
    rows: dict[str, dict[str, float]] = {}
    default_interval = sys.getswitchinterval()
    for scenario, busy, interval in (
        ("", False, default_interval),
        ("_busy", True, default_interval),
        ("_busy_tuned", True, GIL_SWITCH_INTERVAL),
    ):
        sys.setswitchinterval(interval)
        for name, runner in (("ours", _run_ours), ("asyncio", _run_asyncio), ("pycan", _run_pycan)):
            key = f"{name}{scenario}"
            print(f"running {key} for {seconds:.0f} s ...", flush=True)
            rows[key] = await _scenario(runner, busy, seconds)
    sys.setswitchinterval(default_interval)
    print()
    header = ("frames", "missed", "jit p50", "jit p99", "jit max", "bad ctr")
    print(f"{'peer/scenario':<18} " + " ".join(f"{h:>8}" for h in header))
    for key, r in rows.items():
        print(
            f"{key:<18} {r['frames']:8.0f} {r['missed']:8.0f} {r['p50_ms']:6.2f}ms {r['p99_ms']:6.2f}ms "
            f"{r['max_ms']:6.2f}ms {r['bad_counter']:8.0f}"
        )
    print()
    # headline: the product's configuration (the tuned switch interval under load) against its peers
    headline = {
        "ours_p99_jitter_ms": rows["ours"]["p99_ms"],
        "ours_busy_p99_jitter_ms": rows["ours_busy_tuned"]["p99_ms"],
        "asyncio_p99_jitter_ms": rows["asyncio"]["p99_ms"],
        "asyncio_busy_p99_jitter_ms": rows["asyncio_busy_tuned"]["p99_ms"],
        "pycan_busy_p99_jitter_ms": rows["pycan_busy_tuned"]["p99_ms"],
    }
    missed = sum(r["missed"] for key, r in rows.items() if key.startswith("ours"))
    print(" ".join(f"{k}={v:.2f}" for k, v in headline.items()) + f" ours_missed={missed:.0f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="per peer and scenario (default 4)")
    asyncio.run(main(parser.parse_args().seconds))
