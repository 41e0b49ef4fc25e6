"""`lvd replay play --foxglove`: a played log's channels (not only the inputs the player publishes on
Zenoh) reach a real Foxglove WebSocket client at the playback's pace, with their logged payloads."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from contextlib import closing
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from bridge.record.live_view import LiveView
from bridge.record.log_writer import LogWriter
from bridge.sim.vehicle import route_message
from bridge.wire.messages import Message
from bridge.zenoh.session import free_loopback_port
from replay.play.live import LiveMirror
from replay.play.player import Player, PlayOptions
from tests import samples
from tests.bridge.record.foxglove_client import FoxgloveClient
from tests.replay.play.listening import connect
from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import params_for, road

pytestmark = pytest.mark.timeout(60)

LT0 = 1_760_000_000_000_000_000  # ns, log time of the first message
SECONDS = 1.5


def _log(tmp_path: Path) -> Path:
    events: list[tuple[float, Message]] = [(0.0, route_message(road("straight"), params_for("straight"), 1.0, 0))]
    events += [(i / 50, samples.odometry(i)) for i in range(int(SECONDS * 50))]
    events += [(i / 10, samples.camera(i, 300)) for i in range(int(SECONDS * 10))]
    events += [(i / 10 + 0.01, samples.plan(i)) for i in range(int(SECONDS * 10))]
    events.sort(key=lambda e: e[0])
    with LogWriter(tmp_path / "logs", "live", vehicle=PASSENGER_CAR) as writer:
        for t, message in events:
            writer.write(message, LT0 + round(t * 1e9))
    return writer.parts[0]


async def test_a_played_log_is_served_live(tmp_path: Path) -> None:
    path = _log(tmp_path)
    watched = ["/camera/front", "/odometry/pose", "/scene/plan", "/scene/map", "/lvd/plan"]
    options = PlayOptions(rate=2.0, vehicle="livetest", wait_for_subscribers_s=0.0)
    with closing(LiveView("127.0.0.1", 0)) as view:
        client = await FoxgloveClient.connect(view.url)
        await client.wait_for_channels(set(watched))
        await client.subscribe(watched)
        await asyncio.sleep(0.2)  # the server takes the subscription
        async with Player(path, connect(free_loopback_port()), options) as player:
            mirror = LiveMirror(player, view)
            mirror.start()
            got = await client.collect({"/odometry/pose": int(SECONDS * 50), "/scene/plan": 1}, 20.0)
            await player.wait()
            mirror.close(2.0)
        await client.close()
    assert len(got["/odometry/pose"]) == int(SECONDS * 50)  # every one, in order
    poses = [PoseInFrame.FromString(r.payload).pose.position.x for r in got["/odometry/pose"]]
    assert poses == sorted(poses) and poses[0] == pytest.approx(0.0)
    assert [r.log_time for r in got["/odometry/pose"]][:2] == [LT0, LT0 + 20_000_000]  # the logged log times
    assert got["/camera/front"] and got["/lvd/plan"]
    assert SceneUpdate.FromString(got["/scene/map"][0].payload).entities[0].lines
    # at the playback's pace: 1.5 s of log at 2x takes about 0.75 s, not an instant
    wall = got["/odometry/pose"][-1].at - got["/odometry/pose"][0].at
    assert wall > 0.6 * (SECONDS - 0.02) / options.rate, wall


def test_replay_play_refuses_a_non_loopback_view(tmp_path: Path) -> None:
    path = _log(tmp_path)
    done = subprocess.run(
        [sys.executable, "-m", "bridge.cli.main", "replay", "play", str(path), "--foxglove", "0.0.0.0:8765"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done
    assert "not loopback" in done.stderr and "Traceback" not in done.stderr
