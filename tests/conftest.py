"""Shared test configuration: the `vcan` marker skips where no SocketCAN vcan0 exists; `realtime`
tests are rerun where a shared machine starves them."""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Iterator

import pytest

from tests.operator_keys import OperatorKey

VCAN_CHANNEL = os.environ.get("LVD_VCAN_CHANNEL", "vcan0")


def _vcan_unavailable_reason() -> str | None:
    """Why vcan tests cannot run here, or None when they can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return (
            f"the kernel has no SocketCAN ({exc.strerror}); run the vcan tests with "
            "tests/vm/run_vcan.sh or on a Linux host with vcan"
        )
    try:
        sock.bind((VCAN_CHANNEL,))
    except OSError as exc:
        return (
            f"no {VCAN_CHANNEL} interface ({exc.strerror}); create it with "
            f"`sudo ip link add dev {VCAN_CHANNEL} type vcan && sudo ip link set up {VCAN_CHANNEL}`"
        )
    finally:
        sock.close()
    return None


# The real-time tests run the simulator, the daemon, its perception child and the 100 Hz CAN
# thread on the machine's cores at once; a shared two-core machine (hypervisor steal of 5-7 %
# measured) starves them in bursts past the daemon's 100 ms input and ECU timeouts. Each such test
# runs again, at most twice; the reruns are listed in the summary (R, "rerun").
REALTIME_RERUNS = 2
REALTIME_RERUN_DELAY_S = 2.0


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if "realtime" in item.keywords:
            item.add_marker(pytest.mark.flaky(reruns=REALTIME_RERUNS, reruns_delay=REALTIME_RERUN_DELAY_S))
    reason = _vcan_unavailable_reason()
    if reason is None:
        return
    skip = pytest.mark.skip(reason=f"vcan: {reason}")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--update-refs",
        action="store_true",
        default=False,
        help="regenerate the reference data (the golden demo log) instead of checking against it",
    )


EXIT_GRACE_S = 60  # s the interpreter gets to exit after the last test


def pytest_unconfigure(config: pytest.Config) -> None:
    """A test killed by its timeout leaves its threads (and maybe sessions) behind; if the process
    has not exited this long after the run, print every thread's stack and exit with 1 instead of
    hanging CI until its own limit."""
    import faulthandler
    import sys

    faulthandler.dump_traceback_later(EXIT_GRACE_S, exit=True, file=sys.__stderr__)


@pytest.fixture
def operator_key(tmp_path_factory: pytest.TempPathFactory) -> OperatorKey:
    """A fresh operator key pair (files in a temporary folder), to sign engage-key commands."""
    return OperatorKey.create(tmp_path_factory.mktemp("operator-key"))


@pytest.fixture(autouse=True)
def _drop_stream_handlers_of_the_test() -> Iterator[None]:
    """A CLI run in-process (`main([...])`) points the root logger at the stderr of the moment
    (`bridge.runtime.log_lines.configure_logging`, `logging.basicConfig`): under pytest, that test's
    capture, closed after it; a thread of a later test that logs there writes to a closed file. The
    plain stream handlers a test added are removed after it (pytest's own are subclasses)."""
    root = logging.getLogger()
    before, level = set(root.handlers), root.level
    yield
    for handler in root.handlers[:]:
        if type(handler) is logging.StreamHandler and handler not in before:
            root.removeHandler(handler)
    root.setLevel(level)
