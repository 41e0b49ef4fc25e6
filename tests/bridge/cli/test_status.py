"""`lvd status` against a real Status publisher on a loopback Zenoh session (scouting off), the
timeout path, bad arguments, and the pure formatting."""

from __future__ import annotations

import argparse
import io
import json
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from bridge.cli.status import add_status_command, format_status, run_status_command
from bridge.wire.messages import CommandResult, InputHealth, Status, key_expr
from bridge.zenoh.pubsub import Publisher
from bridge.zenoh.session import ZenohSettings, free_loopback_port, open_session

PUBLISH_PERIOD = 0.05  # s; faster than the daemon's 1 Hz to keep the tests short


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lvd")
    add_status_command(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["status", *argv])


def sample_status(seq: int) -> Status:
    return Status(
        stamp=time.time(),
        seq=seq,
        state="engaged",
        inputs={
            "camera": InputHealth(alive=True, age_s=0.012, rate_hz=20.1, rejected=1, dropped=2),
            "odometry": InputHealth(alive=True, age_s=0.004, rate_hz=99.7),
            "route": InputHealth(alive=False),
        },
        counters={"can.tx": 100 + seq, "can.rx": 200, "fault.ecu_fault": 0, "mpc.fallback": 1},
        latencies_ms={"mpc": 0.41, "perception": 3.2, "end_to_end": 9.5},
    )


@contextmanager
def status_daemon(
    vehicle: str,
    *,
    garbage: bool = False,
    pause_s: float = 0.0,
    statuses: Callable[[int], Status] = sample_status,
    subscribe: Mapping[str, Callable[[zenoh.Sample], None]] | None = None,
) -> Iterator[str]:
    """A session listening on a free loopback port that publishes `statuses(seq)` (or garbage) until
    exit, with callback subscribers on the keys of `subscribe`; yields the endpoint to connect to.
    With `pause_s`, it waits for a subscriber, publishes 3, goes silent for `pause_s` s, then goes on."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    stop = threading.Event()
    with open_session(ZenohSettings(listen=[endpoint])) as session, Publisher(session, vehicle, Status) as pub:
        subscribers = [session.declare_subscriber(key, callback) for key, callback in (subscribe or {}).items()]

        def publish() -> None:
            seq = 0
            while not stop.wait(PUBLISH_PERIOD):
                if pause_s and not pub.matching:
                    continue
                if pause_s and seq == 3:
                    stop.wait(pause_s)
                if garbage:
                    session.put(key_expr(vehicle, Status), b"not a status")
                else:
                    pub.publish(statuses(seq))
                seq += 1

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            yield endpoint
        finally:
            stop.set()
            thread.join(5.0)
            for subscriber in subscribers:
                subscriber.undeclare()


def vehicle_name() -> str:
    return f"t{uuid.uuid4().hex[:8]}"


def test_prints_the_live_status() -> None:
    vehicle = vehicle_name()
    out = io.StringIO()
    with status_daemon(vehicle) as endpoint:
        rc = run_status_command(parse("--vehicle", vehicle, "--zenoh-connect", endpoint), out)
    assert rc == 0
    text = out.getvalue()
    assert text.startswith("state: engaged  (seq ")
    assert "  camera      yes     20.1  0.012         1        2" in text
    assert "  route        NO      0.0  never         0        0" in text
    assert "  perception  3.20" in text and "mpc: fallback 1" in text
    assert "  can: rx 200  tx 1" in text


def test_json_prints_the_raw_message() -> None:
    vehicle = vehicle_name()
    out = io.StringIO()
    with status_daemon(vehicle) as endpoint:
        rc = run_status_command(parse("--vehicle", vehicle, "--zenoh-connect", endpoint, "--json"), out)
    assert rc == 0
    (line,) = out.getvalue().splitlines()
    status = Status.model_validate_json(line)
    expected = sample_status(status.seq).model_dump(exclude={"stamp"})
    assert status.model_dump(exclude={"stamp"}) == expected
    route = json.loads(line)["inputs"]["route"]
    assert route["alive"] is False and route["age_s"] is None  # JSON, as published


def test_count_watches_several_statuses() -> None:
    vehicle = vehicle_name()
    out = io.StringIO()
    with status_daemon(vehicle) as endpoint:
        rc = run_status_command(parse("--vehicle", vehicle, "--zenoh-connect", endpoint, "--json", "--count", "3"), out)
    assert rc == 0
    seqs = [Status.model_validate_json(line).seq for line in out.getvalue().splitlines()]
    assert len(seqs) == 3 and seqs == sorted(set(seqs))


def test_watch_reports_a_silent_daemon_once_and_goes_on(capsys: pytest.CaptureFixture[str]) -> None:
    vehicle = vehicle_name()
    out = io.StringIO()
    with status_daemon(vehicle, pause_s=1.5) as endpoint:
        argv = ("--vehicle", vehicle, "--zenoh-connect", endpoint, "--json", "--count", "5", "--timeout", "0.4")
        rc = run_status_command(parse(*argv), out)
    assert rc == 0
    seqs = [Status.model_validate_json(line).seq for line in out.getvalue().splitlines()]
    assert len(seqs) == 5 and seqs[-1] >= 3  # some from before the silence, some after
    err = capsys.readouterr().err
    assert err == f"lvd status: no status for 0.4 s on lvd/{vehicle}/status at {endpoint}\n"


def test_no_daemon_is_exit_1_with_a_clear_message(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"  # nobody listens there
    rc = run_status_command(
        parse("--vehicle", "nobody", "--zenoh-connect", endpoint, "--timeout", "0.3"), io.StringIO()
    )
    assert rc == 1
    assert (
        capsys.readouterr().err == f"lvd status: no daemon publishing on lvd/nobody/status at {endpoint} within 0.3 s\n"
    )


def test_a_daemon_that_publishes_elsewhere_times_out(capsys: pytest.CaptureFixture[str]) -> None:
    with status_daemon(vehicle_name()) as endpoint:  # a live session, but another vehicle
        rc = run_status_command(
            parse("--vehicle", "other", "--zenoh-connect", endpoint, "--timeout", "0.5"), io.StringIO()
        )
    assert rc == 1
    assert "no daemon publishing on lvd/other/status" in capsys.readouterr().err


def test_only_garbage_is_counted_and_reported(capsys: pytest.CaptureFixture[str]) -> None:
    vehicle = vehicle_name()
    with status_daemon(vehicle, garbage=True) as endpoint:
        rc = run_status_command(
            parse("--vehicle", vehicle, "--zenoh-connect", endpoint, "--timeout", "0.6"), io.StringIO()
        )
    assert rc == 1
    err = capsys.readouterr().err
    assert "within 0.6 s (" in err and "invalid payload(s) rejected: bad_magic x" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--zenoh-connect", "tcp/10.0.0.1:7447"], "not loopback"),
        (["--vehicle", "a/b"], "vehicle name"),
        (["--timeout", "0"], "--timeout must be positive"),
        (["--count", "0"], "--count must be at least 1"),
    ],
)
def test_bad_arguments_are_exit_2(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert run_status_command(parse(*argv), io.StringIO()) == 2
    assert message in capsys.readouterr().err


def test_format_status_basic_fields() -> None:
    status = Status(stamp=1_700_000_000.25, seq=7, state="standby")
    assert format_status(status) == "state: standby  (seq 7, 2023-11-14 22:13:20.250 UTC)"
    assert format_status(status, now=1_700_000_001.75).endswith("UTC, 1.5 s ago)")


def test_format_status_groups_percentile_keys_per_stage_in_pipeline_order() -> None:
    latencies = {
        "camera_to_can_p50": 9.1,
        "camera_to_can_p99": 12.25,
        "mpc_p99": 0.5,
        "mpc_p50": 0.3,
        "vision_p50": 3.0,
        "zeta": 1.0,
    }
    status = Status(stamp=1_700_000_000.0, seq=2, state="engaged", latencies_ms=latencies)
    assert format_status(status).splitlines()[1:] == [
        "latencies (ms):",
        "  vision         p50   3.00",
        "  mpc            p50   0.30  p99   0.50",
        "  camera_to_can  p50   9.10  p99  12.25",
        "  zeta           1.00",
    ]


class LatencyStats(BaseModel):
    model_config = ConfigDict(frozen=True)

    p50_ms: float
    p99_ms: float
    max_ms: float


class MpcStats(BaseModel):
    model_config = ConfigDict(frozen=True)

    solves: int
    solve_p99_ms: float
    last_status: str


class RicherInputHealth(InputHealth):
    freq_ok: bool = True
    expected_hz: float | None = None


class RicherStatus(Status):
    """The fields the report asks to add to Status, to check format_status shows them."""

    policy: str = ""
    reasons: tuple[str, ...] = ()
    values: dict[str, float] = Field(default_factory=dict)
    mpc: MpcStats | None = None
    inputs: dict[str, RicherInputHealth] = Field(default_factory=dict)  # type: ignore[assignment]
    latencies_ms: dict[str, LatencyStats] = Field(default_factory=dict)  # type: ignore[assignment]


def test_format_status_shows_the_richer_fields_when_present() -> None:
    status = RicherStatus(
        stamp=1_700_000_000.0,
        seq=1,
        state="degraded",
        policy="lvd-nmpc",
        reasons=("camera: rate 9.0 Hz, expected 20 Hz", "mpc_failing"),
        values={"speed": 4.25, "c": 0.0125},
        mpc=MpcStats(solves=1200, solve_p99_ms=0.43, last_status="solved"),
        inputs={"camera": RicherInputHealth(alive=True, age_s=0.05, rate_hz=9.0, freq_ok=False, expected_hz=20.0)},
        latencies_ms={"mpc": LatencyStats(p50_ms=0.2, p99_ms=0.45, max_ms=0.9)},
        counters={"fault.mpc_failing": 3},
    )
    lines = format_status(status).splitlines()
    assert lines[0] == "state: degraded  policy: lvd-nmpc  (seq 1, 2023-11-14 22:13:20.000 UTC)"
    assert lines[1:4] == ["degraded because:", "  - camera: rate 9.0 Hz, expected 20 Hz", "  - mpc_failing"]
    assert "  camera    yes  9.0/20 LOW  0.050         0        0" in lines
    assert "  mpc  p50   0.20  p99   0.45  max   0.90" in lines
    assert "mpc: solves 1200  solve_p99_ms 0.43  last_status solved" in lines
    assert "faults: mpc_failing 3" in lines
    assert lines[-1] == "values: c 0.0125  speed 4.25"


def test_format_status_lists_the_engage_commands() -> None:
    commands = (
        CommandResult(stamp=1.0, outcome="refused", reason="unsigned: not a signed command (raw 'engage')"),
        CommandResult(stamp=2.0, key_id="alice", counter=7, command="engage", outcome="accepted", reason="engaged"),
    )
    text = format_status(Status(stamp=1_700_000_000.0, seq=1, state="engaged", commands=commands))
    assert text.splitlines()[-3:] == [
        "commands:",
        "  ? from ? (counter 0): refused: unsigned: not a signed command (raw 'engage')",
        "  engage from alice (counter 7): accepted: engaged",
    ]
    assert "commands" not in format_status(sample_status(0))
    assert "commands" not in Status(stamp=1.0, seq=0, state="engaged").model_dump_json()  # left out when none


def test_config_gives_the_session_and_connect_replaces_its_endpoints(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    vehicle = vehicle_name()
    config = tmp_path / "client.toml"
    with status_daemon(vehicle) as endpoint:
        config.write_text(f'[zenoh]\nconnect = ["{endpoint}"]\nshared_memory = false\n')
        assert run_status_command(parse("--vehicle", vehicle, "--config", str(config), "--json"), io.StringIO()) == 0
        config.write_text('[zenoh]\nconnect = ["tcp/127.0.0.1:1"]\n')
        args = parse("--vehicle", vehicle, "--config", str(config), "--zenoh-connect", endpoint, "--json")
        assert run_status_command(args, io.StringIO()) == 0
    config.write_text('[zenoh]\nconnect = ["tcp/10.0.0.1:7447"]\n')
    assert run_status_command(parse("--config", str(config)), io.StringIO()) == 2
    assert "not loopback" in capsys.readouterr().err
    assert run_status_command(parse("--config", str(tmp_path / "missing.toml")), io.StringIO()) == 2
    assert "missing.toml" in capsys.readouterr().err


class _Terminal(io.StringIO):
    """An output that says it is a terminal (what `lvd status --watch` redraws on)."""

    def isatty(self) -> bool:
        return True


def test_watch_redraws_in_place_on_a_terminal_and_prints_plain_lines_into_a_pipe() -> None:
    vehicle = vehicle_name()
    tty, pipe = _Terminal(), io.StringIO()
    with status_daemon(vehicle) as endpoint:
        argv = ("--vehicle", vehicle, "--zenoh-connect", endpoint, "--count", "3")
        assert run_status_command(parse(*argv), tty) == 0
        assert run_status_command(parse(*argv), pipe) == 0
    # on the terminal: the cursor moved back up over the last status before each new one
    assert "\x1b[2K" in tty.getvalue() and "\x1b[1A" in tty.getvalue()
    # piped: no control sequences, each status printed in full, blank-line separated
    assert "\x1b" not in pipe.getvalue()
    assert pipe.getvalue().count("engaged") >= 3
