"""Authenticated engage/disengage against the real daemon (tests/bridge/daemon/harness.py: loopback
Zenoh, the virtual bus, the simulated vehicle): unsigned, forged, unknown-key, wrongly addressed,
wildcard, expired, far-future and replayed commands are refused, counted by reason and logged, and
never move the car; `lvd engage` signs, waits for the daemon's answer and exits with it; a
disengage while moving runs the minimum-risk stop instead of dropping Enable at speed."""

from __future__ import annotations

import argparse
import asyncio
import threading
import time
from pathlib import Path

import pytest

from bridge.can.safety import EngagementState
from bridge.cli.engage import add_engage_commands, run_engage_command
from bridge.daemon.supervisor import MAX_PENDING_COMMANDS
from bridge.wire.messages import Status
from bridge.wire.signed import decode_command
from bridge.zenoh.pubsub import LatestSubscriber
from bridge.zenoh.session import ZenohSettings, free_loopback_port, open_session
from replay.log.reader import read_log
from tests.bridge.daemon.harness import Drive, check_envelope, drive
from tests.operator_keys import OperatorKey
from tests.security.heap import KiB, bounded_growth
from tests.security.hostile import at_standstill, enabled_since

pytestmark = [pytest.mark.timeout(150), pytest.mark.realtime]

STOP_S = 8.0  # s, bound on the minimum-risk stop and the powertrain's lag to standstill
FLOOD_PAYLOAD = b"engage " * 140  # ~1 KB of raw text (under the size cap): refused as unsigned


def lvd_engage(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lvd")
    add_engage_commands(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["engage", *argv])


async def run_cli(*argv: str) -> int:
    """`lvd engage ...` off the loop (it runs an event loop of its own)."""
    return await asyncio.to_thread(run_engage_command, lvd_engage(*argv))


def refused(d: Drive) -> dict[str, int]:
    prefix = "engage.refused."
    return {k.removeprefix(prefix): v for k, v in d.daemon.status().counters.items() if k.startswith(prefix)}


async def ready(d: Drive) -> None:
    """Healthy and seeing the ECUs: an engage would be obeyed."""
    await d.wait_for(lambda: d.daemon.perception is not None and not d.daemon.reasons, 30, "the daemon ready")


async def test_hostile_commands_are_refused_by_reason_and_signed_ones_obeyed(
    tmp_path: Path, operator_key: OperatorKey, capsys: pytest.CaptureFixture[str]
) -> None:
    mallory = OperatorKey.create(tmp_path / "mallory", "mallory")  # a key the daemon does not know
    impostor = OperatorKey.create(tmp_path / "impostor", operator_key.key_id)  # the operator's id, another key
    async with drive(tmp_path, overrides=(operator_key.override(),), engage_mode="manual") as d:
        vehicle = d.daemon.settings.vehicle
        key = f"lvd/{vehicle}/engage"
        await ready(d)
        # a client on the vehicle's network: it sees the daemon's status and the operator's commands
        with open_session(ZenohSettings(mode="client", connect=[d.endpoint])) as attacker:
            captured: list[bytes] = []
            sniffer = attacker.declare_subscriber(key, lambda s: captured.append(s.payload.to_bytes()))
            async with LatestSubscriber(attacker, vehicle, Status) as status:
                await status.next(5.0)  # routes to the daemon exist
                hostile = {
                    "unsigned": (key, b"engage"),
                    "wildcard_key": ("lvd/*/engage", operator_key.payload(vehicle)),
                    "wrong_vehicle": (key, operator_key.payload("car2")),
                    "unknown_key": (key, mallory.payload(vehicle)),
                    "bad_signature": (key, impostor.payload(vehicle)),
                    "expired": (key, operator_key.payload(vehicle, expires_in=-1.0)),
                    "too_far_future": (key, operator_key.payload(vehicle, expires_in=3600.0)),
                }
                for topic, payload in hostile.values():
                    attacker.put(topic, payload)
                await d.wait_for(lambda: set(refused(d)) >= set(hostile), 10, "every hostile command refused")
                assert all(refused(d)[reason] == 1 for reason in hostile), refused(d)
                assert d.daemon.bridge.state is EngagementState.DISENGAGED
                assert d.daemon.counters["engaged"] == 0
                assert not any(c.enable for c in d.tap.steering)
                # the results are on the status the daemon publishes
                await d.wait_for(lambda: status.latest is not None and len(status.latest.commands) >= 7, 5, "results")
                latest = status.latest
                assert latest is not None
                assert {c.reason.partition(":")[0] for c in latest.commands} >= set(hostile)

                # a flood: every payload refused or dropped unread (a bounded queue), one event per reason;
                # in bursts of the pending cap (the simulator shares this process: one long burst starves
                # its odometry), so that most are checked: a result kept per command would hold MiBs
                flood, burst = 2000, MAX_PENDING_COMMANDS
                # (a result kept per checked command, ~0.8 KB, would be over 3 times the bound)
                async with bounded_growth(d.daemon, f"a flood of {flood} unsigned engage payloads", 512 * KiB):
                    for _ in range(flood // burst):
                        for _ in range(burst):
                            attacker.put(key, FLOOD_PAYLOAD)
                        await asyncio.sleep(0.01)
                    await d.wait_for(
                        lambda: refused(d)["unsigned"] - 1 + d.daemon.status().counters["engage.dropped"] == flood,
                        20,
                        "the flood counted",
                    )
                assert d.daemon.bridge.state is EngagementState.DISENGAGED
                await ready(d)

                # the operator: signed, confirmed by the daemon
                seen = len(captured)
                on = ("--key", str(operator_key.private_path), "--vehicle", vehicle, "--zenoh-connect", d.endpoint)
                assert await run_cli(*on) == 0
                assert "engage accepted by the daemon: engaged" in capsys.readouterr().out
                assert d.daemon.bridge.state is EngagementState.ENGAGED
                await d.wait_for(lambda: len(captured) > seen, 5, "the operator's command seen on the network")
                engage_payload = captured[-1]
                sniffed = decode_command(engage_payload)
                assert (sniffed.key_id, sniffed.command) == (operator_key.key_id, "engage")

                # moving: a disengage stops the car under control (Enable stays 1) instead of letting go
                await d.wait_for(lambda: d.sim.ecu_service.powertrain.speed > 1.5, 30, "the car moving")
                since = time.monotonic()
                off = (
                    "--off",
                    "--key",
                    str(operator_key.private_path),
                    "--vehicle",
                    vehicle,
                    "--zenoh-connect",
                    d.endpoint,
                )
                assert await run_cli(*off) == 0
                assert "minimum-risk stop" in capsys.readouterr().out
                assert d.daemon.bridge.state in (EngagementState.DEGRADED, EngagementState.SAFE_STOP)
                await d.wait_for(lambda: at_standstill(d), STOP_S, "the standstill")
                assert all(enabled_since(d, since)), "Enable dropped while the car was moving"

                # the captured engage, replayed at standstill, does not re-engage
                attacker.put(key, engage_payload)
                await d.wait_for(lambda: refused(d).get("replayed", 0) == 1, 5, "the replay refused")
                assert d.daemon.bridge.state is EngagementState.SAFE_STOP
                # at standstill a disengage lets go
                assert await run_cli(*off) == 0
                assert d.daemon.bridge.state is EngagementState.DISENGAGED
            sniffer.undeclare()
        check_envelope(d.tap, d.params)
        log_dir = d.daemon.log.run_dir if d.daemon.log is not None else None
    assert log_dir is not None
    events = [r.value for r in read_log(log_dir) if r.topic == "/events"]
    texts = [str(e.get("text", "")) for e in events]
    for reason in (*hostile, "replayed"):
        assert any(f"command refused ({reason}:" in t for t in texts), reason


async def test_lvd_engage_exits_1_with_the_daemons_reason(
    tmp_path: Path, operator_key: OperatorKey, capsys: pytest.CaptureFixture[str]
) -> None:
    """No operator keys configured (the default): remote engage is off, and `lvd engage` says so;
    a key id the daemon does not know, likewise; no daemon: exit 1 after the timeout."""
    async with drive(tmp_path, engage_mode="manual") as d:
        vehicle = d.daemon.settings.vehicle
        await ready(d)
        common = ("--key", str(operator_key.private_path), "--vehicle", vehicle, "--zenoh-connect", d.endpoint)
        assert await run_cli(*common) == 1
        assert "refused by the daemon: no_operator_keys" in capsys.readouterr().err
        assert await run_cli(*common, "--key-id", "bob", "--off") == 1
        assert "refused by the daemon: no_operator_keys" in capsys.readouterr().err
        assert d.daemon.bridge.state is EngagementState.DISENGAGED
        assert refused(d) == {"no_operator_keys": 2}
    # a Zenoh peer that is no daemon: nobody publishes a status
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with open_session(ZenohSettings(listen=[endpoint])):
        args = ("--key", str(operator_key.private_path), "--zenoh-connect", endpoint, "--timeout", "1")
        assert await run_cli(*args) == 1
    assert "no daemon publishing on lvd/sim/status" in capsys.readouterr().err
    # nothing listening at all
    assert await run_cli("--key", str(operator_key.private_path), "--zenoh-connect", endpoint, "--timeout", "1") == 1
    assert "lvd engage:" in capsys.readouterr().err


async def _put_command(d: Drive, payload: bytes) -> None:
    """An operator's client session (off the loop: opening one blocks) puts `payload` on the engage
    key once the daemon's status reaches it (so that its put is routed to the daemon too)."""
    vehicle = d.daemon.settings.vehicle

    def put() -> None:
        routed = threading.Event()
        with open_session(ZenohSettings(mode="client", connect=[d.endpoint])) as operator:
            sub = operator.declare_subscriber(f"lvd/{vehicle}/status", lambda _sample: routed.set())
            assert routed.wait(10.0), "no status from the daemon"
            operator.put(f"lvd/{vehicle}/engage", payload)
            time.sleep(0.2)  # the put leaves before the session closes
            sub.undeclare()

    await asyncio.to_thread(put)


async def test_a_command_captured_before_a_restart_is_still_a_replay_after_it(
    tmp_path: Path, operator_key: OperatorKey
) -> None:
    """The daemon keeps the highest counter per key in its counter file: restarted, it refuses an
    engage captured before the restart (still within its validity); a fresh one engages. A
    counter file that does not load: the daemon runs, says why, and refuses every remote command."""
    overrides = (operator_key.override(),)
    async with drive(tmp_path, overrides=overrides, engage_mode="manual") as d:
        await ready(d)
        captured = operator_key.payload(d.daemon.settings.vehicle, expires_in=29.0)
        await _put_command(d, captured)
        await d.wait_for(lambda: d.daemon.bridge.state is EngagementState.ENGAGED, 10, "the engage")
        counter_file = d.daemon.settings.counter_file
    assert counter_file.parent == tmp_path and counter_file.exists()
    async with drive(tmp_path, overrides=overrides, engage_mode="manual") as d:  # the restart
        await _put_command(d, captured)
        await d.wait_for(lambda: refused(d).get("replayed", 0) == 1, 10, "the replay refused")
        assert decode_command(captured).expires_at > time.time(), "the captured engage expired: no replay tested"
        assert d.daemon.bridge.state is EngagementState.DISENGAGED and d.daemon.counters["engaged"] == 0
        await ready(d)
        await _put_command(d, operator_key.payload(d.daemon.settings.vehicle))
        await d.wait_for(lambda: d.daemon.bridge.state is EngagementState.ENGAGED, 10, "the fresh engage")
    counter_file.write_text(counter_file.read_text()[:-3])  # cut short
    async with drive(tmp_path, overrides=overrides, engage_mode="manual") as d:
        await ready(d)
        await _put_command(d, operator_key.payload(d.daemon.settings.vehicle))
        await d.wait_for(lambda: refused(d).get("counters_unreadable", 0) == 1, 10, "the command refused")
        assert d.daemon.bridge.state is EngagementState.DISENGAGED
        assert d.daemon.log is not None
        log_dir = d.daemon.log.run_dir
    texts = [str(r.value.get("text", "")) for r in read_log(log_dir) if r.topic == "/events"]
    assert any(t.startswith("operator command counters unreadable") for t in texts), texts
