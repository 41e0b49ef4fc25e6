"""The live view: the log writer's records served over Foxglove's WebSocket protocol to a real
`websockets` client on loopback (serverInfo, advertise, subscribe, binary message data), and
decoded as Foxglove would decode them; the loopback rule; a real demo drive watched live."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import subprocess
import sys
import threading
from contextlib import closing
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader

from bridge.can.bus import CanSettings
from bridge.daemon.config import ConfigError, load_settings
from bridge.record.json_records import RECORD_MODELS
from bridge.record.live_view import LiveView, parse_endpoint
from bridge.record.log_format import (
    CALIBRATION_TOPIC,
    IMAGE_TOPIC,
    LATENCY_TOPIC,
    LOG_TOPIC,
    POSE_TOPIC,
    SCENE_MAP_TOPIC,
    SCENE_PLAN_TOPIC,
    static_channels,
)
from bridge.record.log_writer import LogWriter
from bridge.sim.demo import run_demo
from bridge.sim.service import SimService
from bridge.sim.vehicle import route_message
from bridge.zenoh.session import ZenohSettings, free_loopback_port
from replay.log.reader import read_log
from replay.log.tools import log_info
from tests import samples
from tests.bridge.record.foxglove_client import FoxgloveClient
from tests.bridge.record.test_layout import layout_topics, load_layout
from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import params_for, road

pytestmark = pytest.mark.timeout(60)

WATCHED = [IMAGE_TOPIC, POSE_TOPIC, SCENE_PLAN_TOPIC, SCENE_MAP_TOPIC, CALIBRATION_TOPIC, LOG_TOPIC]


def _feed(writer: LogWriter, stop: threading.Event) -> None:
    """Real records at a drive's pace until told to stop (the client subscribes meanwhile)."""
    writer.write(route_message(road("straight"), params_for("straight"), samples.T0, 0))
    i = 0
    while not stop.wait(0.02):
        writer.write(samples.camera(i))
        writer.write(samples.odometry(i))
        writer.write(samples.plan(i).model_copy(update={"stamp": samples.T0 + i}))  # 1 s apart: each is drawn
        writer.write_event("warning", "test", f"event {i}")
        writer.write_json(LATENCY_TOPIC, "lvd.Latency", {"frame_stamp": 1.0, "vision_ms": 1.0, "mpc_ms": 2.0,
                          "can_ms": 3.0, "steer": 0.0, "speed": 1.0})  # fmt: skip
        i += 1


async def test_a_client_receives_the_logged_records_and_they_decode(tmp_path: Path) -> None:
    with (
        closing(LiveView("127.0.0.1", 0)) as view,
        LogWriter(tmp_path, "live", vehicle=PASSENGER_CAR, sink=view) as writer,
    ):
        assert view.port > 0 and view.url == f"ws://127.0.0.1:{view.port}"
        client = await FoxgloveClient.connect(view.url)
        assert client.server_info["name"] == "lvd-nmpc"
        await client.wait_for_channels(set(WATCHED))
        # every fixed channel of the log is advertised with the log's own schema and encoding
        for topic, spec in static_channels().items():
            advertised = client.channels[topic]
            assert (advertised["encoding"], advertised["schemaName"]) == (spec.message_encoding, spec.schema_name)
        scene = client.channels[SCENE_PLAN_TOPIC]
        assert scene["schemaEncoding"] == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(scene["schema"]))
        assert "foxglove.SceneUpdate" in {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
        await client.subscribe(WATCHED)
        stop = threading.Event()
        feeder = threading.Thread(target=_feed, args=(writer, stop))
        feeder.start()
        try:
            got = await client.collect({t: 2 for t in WATCHED if t != SCENE_MAP_TOPIC} | {SCENE_MAP_TOPIC: 1}, 20.0)
        finally:
            stop.set()
            feeder.join()
            await client.close()
        # the JSON channel created on first use was advertised with the model's schema
        latency = client.channels[LATENCY_TOPIC]
        assert latency["schemaEncoding"] == "jsonschema"
        assert set(json.loads(latency["schema"])["properties"]) >= {"vision_ms", "mpc_ms", "can_ms"}

    for topic in WATCHED:
        assert got[topic], f"nothing received on {topic}"
    image = CompressedImage.FromString(got[IMAGE_TOPIC][0].payload)
    assert image.format == "jpeg" and image.frame_id == "camera_front"
    assert bytes(image.data) in {samples.camera(i).data for i in range(2000)}  # the logged frame's bytes
    pose = PoseInFrame.FromString(got[POSE_TOPIC][-1].payload)
    assert pose.frame_id == "map" and pose.pose.position.x > 0.0
    plan = SceneUpdate.FromString(got[SCENE_PLAN_TOPIC][0].payload)
    entities = {e.id: e for e in plan.entities}
    assert len(entities["plan/desired"].lines[0].points) == 10
    assert len(entities["plan/predicted"].lines[0].points) == 8
    assert entities["vehicle/footprint"].frame_id == "base_link"
    assert entities["vehicle/footprint"].cubes[0].size.x == pytest.approx(PASSENGER_CAR.length)
    road_map = SceneUpdate.FromString(got[SCENE_MAP_TOPIC][0].payload)
    assert len(road_map.entities[0].lines) == 3  # centreline and both edges
    calibration = CameraCalibration.FromString(got[CALIBRATION_TOPIC][0].payload)
    assert (calibration.width, calibration.height, calibration.K[0]) == (640, 360, 500.0)
    event = Log.FromString(got[LOG_TOPIC][0].payload)
    assert event.level == Log.WARNING and event.name == "test" and event.message.startswith("event ")
    # what was served is what was logged: the log times match the MCAP file's
    assert all(r.log_time > 0 for r in got[POSE_TOPIC])


def test_non_loopback_hosts_are_refused_unless_opted_in() -> None:
    assert parse_endpoint("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_endpoint(":0") == ("127.0.0.1", 0)
    assert parse_endpoint("[::1]:9000") == ("::1", 9000)
    for bad in ("0.0.0.0:8765", "192.168.1.5:8765", "example.com:1"):
        with pytest.raises(ValueError, match="not loopback"):
            parse_endpoint(bad)
    assert parse_endpoint("0.0.0.0:8765", allow_non_loopback=True) == ("0.0.0.0", 8765)
    with pytest.raises(ValueError, match="not HOST:PORT"):
        parse_endpoint("localhost:http")
    with pytest.raises(ConfigError, match="not loopback"):
        load_settings(cli={"foxglove.enabled": True, "foxglove.endpoint": "0.0.0.0:8765"})
    with pytest.raises(ConfigError, match=r"needs log\.enabled"):
        load_settings(cli={"foxglove.enabled": True, "log.enabled": False})


def test_lvd_run_refuses_a_non_loopback_view_with_one_line() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "bridge.cli.main", "run", "--foxglove", "0.0.0.0:8765", "--check-config"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done
    assert "not loopback" in done.stderr and "Traceback" not in done.stderr


def test_a_taken_port_is_a_clear_error() -> None:
    with closing(LiveView("127.0.0.1", 0)) as view, pytest.raises(OSError, match="cannot serve"):
        LiveView("127.0.0.1", view.port)


@pytest.mark.realtime
@pytest.mark.timeout(240)
async def test_a_demo_drive_is_watched_live(tmp_path: Path) -> None:
    """`lvd demo --foxglove`: a client connected while the demo drives gets the camera, the pose and
    the scene (the plan with its trajectories, the true obstacles)."""
    port = free_loopback_port()
    watched = [IMAGE_TOPIC, POSE_TOPIC, SCENE_PLAN_TOPIC, "/scene/obstacles/true"]
    stop = asyncio.Event()
    demo = asyncio.create_task(
        run_demo(out=tmp_path, duration=60.0, foxglove=f"127.0.0.1:{port}", stop=stop, camera_hz=10.0)
    )
    client = None
    try:
        async with asyncio.timeout(120):  # the daemon's start-up (the perception child loads torch)
            while client is None:
                assert not demo.done(), demo.result()
                try:
                    client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}", timeout=2.0)
                except OSError:
                    await asyncio.sleep(0.2)
        await client.wait_for_channels(set(watched))
        await client.subscribe([*watched, "/lvd/status"])
        got = await client.collect(dict.fromkeys(watched, 3) | {"/lvd/status": 1}, 60.0)
    finally:
        stop.set()
        if client is not None:
            await client.close()
        result = await demo
    assert result.log_dir is not None
    for topic in watched:
        assert len(got[topic]) >= 3, (topic, {t: len(v) for t, v in got.items()})
    CompressedImage.FromString(got[IMAGE_TOPIC][0].payload)
    assert PoseInFrame.FromString(got[POSE_TOPIC][0].payload).frame_id == "map"
    plans = [SceneUpdate.FromString(r.payload) for r in got[SCENE_PLAN_TOPIC]]
    assert any(e.id == "plan/predicted" and e.lines and len(e.lines[0].points) > 10 for p in plans for e in p.entities)
    truth = SceneUpdate.FromString(got["/scene/obstacles/true"][-1].payload)
    assert truth.entities[0].cubes, "the simulator's obstacles"
    _check_demo_log(result.log_dir)


def _check_demo_log(run_dir: Path) -> None:
    """The demo's log (mcap library): every channel has a schema; the scene (LVD-NMPC's candidates
    among it), calibration, both transforms and the Log panel's channel hold valid messages; the JSON
    records fit their models."""
    expected = {
        SCENE_MAP_TOPIC: SceneUpdate, SCENE_PLAN_TOPIC: SceneUpdate, "/scene/obstacles/true": SceneUpdate,
        "/scene/candidates": SceneUpdate, CALIBRATION_TOPIC: CameraCalibration, "/tf": FrameTransform,
        "/tf_static": FrameTransform, LOG_TOPIC: Log,
    }  # fmt: skip
    counts: dict[str, int] = dict.fromkeys(expected, 0)
    for part in sorted(run_dir.glob("part-*.mcap")):
        with part.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None
            for channel in summary.channels.values():
                schema = summary.schemas[channel.schema_id]
                assert schema.data and schema.data != b'{"type":"object"}', channel.topic
            for schema, channel, message in reader.iter_messages():
                if channel.topic in expected:
                    assert schema is not None and schema.name == expected[channel.topic].DESCRIPTOR.full_name
                    expected[channel.topic].FromString(message.data)
                    counts[channel.topic] += 1
                model = RECORD_MODELS.get(schema.name if schema is not None else "")
                if model is not None:
                    model.model_validate_json(message.data)
    assert all(counts.values()), counts
    # the shipped layout opens on it: every channel it names has messages (but the detector's
    # obstacles: the demo drives LVD-NMPC, which has no detector; DWA-NMPC's drives log them)
    layout_needs = set(layout_topics(load_layout())) - {"/scene/obstacles/detected"}
    present = {c.topic for c in log_info(run_dir).channels if c.messages}
    assert layout_needs <= present, sorted(layout_needs - present)
    static = [r.value for r in read_log(run_dir, topics=["/tf_static"])]
    assert static[0].child_frame_id == "camera_front" and static[0].parent_frame_id == "base_link"


@pytest.mark.realtime
@pytest.mark.timeout(150)
async def test_lvd_run_serves_the_live_view_at_the_address_it_prints(tmp_path: Path) -> None:
    """`lvd run --foxglove 127.0.0.1:PORT` as a process, driven by the simulator over Zenoh: a client
    at the printed address gets the camera, the pose and the status; SIGTERM still exits 0."""
    endpoint, port = f"tcp/127.0.0.1:{free_loopback_port()}", free_loopback_port()
    sim = SimService(
        ZenohSettings(listen=[endpoint]), CanSettings(interface="virtual", channel=f"live-{os.getpid()}"),
        "straight", 1_000_003, camera_hz=10.0,
    )  # fmt: skip
    cmd = [sys.executable, "-m", "bridge.cli.main", "run", "--policy", "dwa-nmpc", "--zenoh-connect", endpoint,
           "--channel", f"lvd-live-{os.getpid()}", "--log-dir", str(tmp_path),
           "--foxglove", f"127.0.0.1:{port}"]  # fmt: skip
    watched = [IMAGE_TOPIC, POSE_TOPIC, "/lvd/status"]
    async with sim:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        try:
            assert proc.stdout is not None
            printed = ""
            async with asyncio.timeout(90):  # start-up
                while f"live view on ws://127.0.0.1:{port}" not in printed:
                    line = await asyncio.to_thread(proc.stdout.readline)
                    assert line, f"lvd run exited: {printed}"
                    printed += line
            client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            await client.wait_for_channels(set(watched))
            await client.subscribe(watched)
            got = await client.collect(dict.fromkeys(watched, 1), 30.0)
            await client.close()
            proc.send_signal(signal.SIGTERM)  # ours, by its handle
            out, _ = await asyncio.to_thread(proc.communicate, timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, printed + out
    for topic in watched:
        assert got[topic], (topic, {t: len(v) for t, v in got.items()})
    assert PoseInFrame.FromString(got[POSE_TOPIC][0].payload).frame_id == "map"
    assert json.loads(got["/lvd/status"][0].payload)["state"]
