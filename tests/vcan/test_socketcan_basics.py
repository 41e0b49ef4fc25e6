"""SocketCAN basics over real vcan interfaces, using python-can directly.

These run only where the kernel has vcan (see tests/conftest.py); on a host without
SocketCAN run them with ``tests/vm/run_vcan.sh``, which boots a Debian kernel in a VM.
The guest CPU is emulated (about 16x slower than the host): keep every test short.
"""

from __future__ import annotations

import asyncio
import errno
import os
import threading
from collections.abc import Iterator

import can
import pytest

pytestmark = pytest.mark.vcan

CHANNEL = os.environ.get("LVD_VCAN_CHANNEL", "vcan0")
OTHER_CHANNEL = os.environ.get("LVD_VCAN_CHANNEL2", "vcan1")
MISSING_CHANNEL = "vcan9"

PING_ID = 0x101
PONG_ID = 0x102
ROUND_TRIPS = 200
REPLY_TIMEOUT_S = 5.0


def _bus(channel: str, *ids: int) -> can.BusABC:
    """A socketcan bus that only receives the given standard ids (isolates tests)."""
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    return can.Bus(interface="socketcan", channel=channel, can_filters=filters or None)


@pytest.fixture
def buses() -> Iterator[list[can.BusABC]]:
    """Collects buses opened by a test and shuts them all down afterwards."""
    opened: list[can.BusABC] = []
    yield opened
    for bus in opened:
        bus.shutdown()


async def test_async_notifier_uses_add_reader_and_ping_pong_in_order(buses: list[can.BusABC]) -> None:
    loop = asyncio.get_running_loop()
    ping_bus = _bus(CHANNEL, PONG_ID)
    pong_bus = _bus(CHANNEL, PING_ID)
    buses += [ping_bus, pong_bus]
    assert ping_bus.fileno() >= 0 and pong_bus.fileno() >= 0

    threads_before = set(threading.enumerate())
    ping_reader = can.AsyncBufferedReader()
    pong_reader = can.AsyncBufferedReader()
    ping_notifier = can.Notifier(ping_bus, [ping_reader], loop=loop)
    pong_notifier = can.Notifier(pong_bus, [pong_reader], loop=loop)
    echo_task: asyncio.Task[None] | None = None
    try:
        # The socketcan bus has a file descriptor, so the notifier watches it with
        # loop.add_reader instead of starting a reader thread.
        for notifier, bus in ((ping_notifier, ping_bus), (pong_notifier, pong_bus)):
            assert notifier._readers == [bus.fileno()]
        assert set(threading.enumerate()) - threads_before == set()

        echoed: list[int] = []

        async def echo() -> None:
            for _ in range(ROUND_TRIPS):
                msg = await pong_reader.get_message()
                echoed.append(int.from_bytes(msg.data, "little"))
                pong_bus.send(can.Message(arbitration_id=PONG_ID, data=msg.data, is_extended_id=False))

        echo_task = asyncio.create_task(echo())
        replies: list[int] = []
        for i in range(ROUND_TRIPS):
            ping_bus.send(can.Message(arbitration_id=PING_ID, data=i.to_bytes(2, "little"), is_extended_id=False))
            reply = await asyncio.wait_for(ping_reader.get_message(), REPLY_TIMEOUT_S)
            assert reply.arbitration_id == PONG_ID
            replies.append(int.from_bytes(reply.data, "little"))
        await asyncio.wait_for(echo_task, REPLY_TIMEOUT_S)

        assert echoed == list(range(ROUND_TRIPS))
        assert replies == list(range(ROUND_TRIPS))
        # Still no reader thread after all that traffic.
        assert set(threading.enumerate()) - threads_before == set()
    finally:
        if echo_task is not None and not echo_task.done():
            echo_task.cancel()
        ping_notifier.stop()
        pong_notifier.stop()


def test_missing_interface_raises_enodev() -> None:
    # python-can 4.6 re-raises the bind() error unchanged: a plain OSError
    # ([Errno 19] No such device), not a CanInitializationError.
    with pytest.raises((OSError, can.CanError)) as excinfo:
        bus = can.Bus(interface="socketcan", channel=MISSING_CHANNEL)
        bus.shutdown()
    exc = excinfo.value
    code = exc.errno if isinstance(exc, OSError) else getattr(exc, "error_code", None)
    print(f"python-can raised {type(exc).__module__}.{type(exc).__qualname__}: errno={code} {exc}")
    assert code == errno.ENODEV


def test_frames_stay_on_their_interface(buses: list[can.BusABC]) -> None:
    try:
        other = _bus(OTHER_CHANNEL, 0x301, 0x302)
    except OSError as exc:
        pytest.skip(f"no {OTHER_CHANNEL} interface ({exc.strerror})")
    sender = _bus(CHANNEL)
    same = _bus(CHANNEL, 0x301)
    other_sender = _bus(OTHER_CHANNEL)
    buses += [other, sender, same, other_sender]

    sender.send(can.Message(arbitration_id=0x301, data=b"\x01\x02", is_extended_id=False))
    got = same.recv(timeout=REPLY_TIMEOUT_S)
    assert got is not None and got.arbitration_id == 0x301 and bytes(got.data) == b"\x01\x02"
    assert got.channel == CHANNEL

    # The bus on the other interface sees nothing of it...
    assert other.recv(timeout=0.5) is None
    # ...although it does receive what is sent on its own interface.
    other_sender.send(can.Message(arbitration_id=0x302, data=b"\x03", is_extended_id=False))
    got_other = other.recv(timeout=REPLY_TIMEOUT_S)
    assert got_other is not None and got_other.arbitration_id == 0x302
    assert got_other.channel == OTHER_CHANNEL
    assert same.recv(timeout=0.2) is None
