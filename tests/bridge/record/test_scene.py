"""The scene channels in the log: what the writer derives from real records (route, plan, camera,
perception, events, the simulator's truth), at which rate, and that the camera mount's transform
is the camera model's own geometry (so Foxglove's overlays land where our projection puts them)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from bridge.record import log_format as fmt
from bridge.record.json_records import RECORD_MODELS, record_schema
from bridge.record.log_writer import LogWriter
from bridge.record.scene import PLAN_PERIOD_S, camera_transform
from bridge.sim.vehicle import route_message
from replay.log.reader import read_log
from tests import samples
from vehicle.camera import CameraGeometry
from vehicle.params import MODEL_CAR, PASSENGER_CAR
from vehicle.sim.routes import params_for, road

pytestmark = pytest.mark.timeout(30)

NS = 1_000_000_000


def _perception(i: int, obstacles: list[list[float]]) -> dict[str, object]:
    state = {"stamp": 1.0, "x": 0.0, "y": 0.0, "heading": 0.0, "speed": 1.0, "yaw_rate": 0.0, "steer": 0.0}
    return {"frame_stamp": samples.T0 + i, "frame_seq": i, "state": state, "c": 0.01, "w": 0.5, "steer": None,
            "obstacles": obstacles, "scores": None, "compute_ms": 3.0, "fresh": True, "latency_ms": 20.0}  # fmt: skip


def test_the_writer_derives_the_scene_at_its_rates(tmp_path: Path) -> None:
    t0 = int(samples.T0 * NS)
    with LogWriter(tmp_path, "scene", vehicle=PASSENGER_CAR) as writer:
        route = route_message(road("s-bend"), params_for("s-bend"), samples.T0, 0)
        writer.write(route, t0)
        writer.write(route, t0 + NS // 10)  # unchanged and soon: not drawn again
        for i in range(50):  # plans at 50 Hz for 1 s: the scene at 10 Hz
            writer.write(samples.plan(i), t0 + i * NS // 50)
        for i in range(3):
            writer.write(samples.camera(i), t0 + i * NS // 30)
        writer.write_json(fmt.PERCEPTION_TOPIC, "lvd.Perception", _perception(0, [[5.0, 1.0, 0.8]]), log_time_ns=t0)
        writer.write_json(fmt.PERCEPTION_TOPIC, "lvd.Perception", _perception(1, []), log_time_ns=t0 + NS)  # they went
        writer.write_json(fmt.PERCEPTION_TOPIC, "lvd.Perception", _perception(2, []), log_time_ns=t0 + 2 * NS)
        writer.write_scene_truth([(5.0, 1.2, 0.1, 4.0, 1.8, 1.5)], stamp=samples.T0, log_time_ns=t0)
        writer.write_event("error", "mpc", "solver failed", log_time_ns=t0)
    by_topic: dict[str, list[object]] = {}
    for record in read_log(writer.run_dir):
        by_topic.setdefault(record.topic, []).append(record.value)

    (road_map,) = by_topic[fmt.SCENE_MAP_TOPIC]
    assert road_map.DESCRIPTOR.full_name == "foxglove.SceneUpdate"  # type: ignore[attr-defined]
    centre, left, right = road_map.entities[0].lines  # type: ignore[attr-defined]
    assert len(centre.points) == len(route.waypoints)
    width = route.waypoints[10].width
    assert width is not None
    assert math.dist((left.points[10].x, left.points[10].y), (right.points[10].x, right.points[10].y)) == (
        pytest.approx(width, rel=0.02)
    )
    assert len(by_topic[fmt.SCENE_PLAN_TOPIC]) == pytest.approx(1.0 / PLAN_PERIOD_S, abs=1)
    detected = by_topic[fmt.SCENE_DETECTED_TOPIC]
    assert [len(u.entities[0].cylinders) for u in detected] == [1, 0]  # type: ignore[attr-defined]
    assert detected[0].entities[0].cylinders[0].size.x == pytest.approx(1.6)  # type: ignore[attr-defined]
    (truth,) = by_topic[fmt.SCENE_TRUTH_TOPIC]
    assert truth.entities[0].cubes[0].size.z == pytest.approx(1.5)  # type: ignore[attr-defined]
    assert len(by_topic[fmt.CALIBRATION_TOPIC]) == 3
    assert len(by_topic[fmt.TF_STATIC_TOPIC]) == 1  # once a second of camera frames
    (log,) = by_topic[fmt.LOG_TOPIC]
    assert log.DESCRIPTOR.full_name == "foxglove.Log"  # type: ignore[attr-defined]
    assert (log.level, log.message, log.name) == (Log.ERROR, "solver failed", "mpc")  # type: ignore[attr-defined]


@pytest.mark.parametrize("params", [PASSENGER_CAR, MODEL_CAR], ids=lambda p: p.name)
def test_the_camera_transform_is_the_camera_models_mount(params: object) -> None:
    geometry = CameraGeometry.for_vehicle(params)  # type: ignore[arg-type]
    tf = camera_transform(params, "camera_front", 0)  # type: ignore[arg-type]
    assert isinstance(tf, FrameTransform) and (tf.parent_frame_id, tf.child_frame_id) == ("base_link", "camera_front")
    rotation = Rotation.from_quat([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
    translation = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    points = np.array([[10.0, 2.0, 0.0], [30.0, -3.0, 1.0], [5.0, 0.0, 0.2]])  # vehicle frame, m
    in_camera = geometry.vehicle_to_camera(points)
    np.testing.assert_allclose(rotation.apply(in_camera) + translation, points, atol=1e-9)


def test_the_json_channels_carry_their_models_schemas() -> None:
    for name, model in RECORD_MODELS.items():
        schema = record_schema(name)
        assert schema is not None and schema["properties"] and schema == model.model_json_schema()
    assert record_schema("lvd.Unknown") is None
    RECORD_MODELS["lvd.Perception"].model_validate(_perception(0, [[1.0, 2.0, 0.5]]))


def test_a_route_without_widths_is_drawn_without_edges(tmp_path: Path) -> None:
    with LogWriter(tmp_path, "plain") as writer:
        writer.write(samples.route(0))
    with writer.parts[0].open("rb") as f:
        updates = [m for _, c, m in make_reader(f).iter_messages(topics=[fmt.SCENE_MAP_TOPIC])]
    (update,) = updates
    assert len(SceneUpdate.FromString(update.data).entities[0].lines) == 1


def test_the_log_format_document_names_every_fixed_channel() -> None:
    text = (Path(__file__).resolve().parents[3] / "docs" / "log-format.md").read_text()
    table = text[text.index("| topic | encoding | schema |") :]
    for topic, _, _, schema in fmt.channel_table():
        if topic.startswith(fmt.CAN_DECODED_PREFIX):
            continue  # one row for them all: /can/decoded/<Frame>
        assert f"`{topic}`" in table, topic
        if topic.startswith(fmt.TOPIC_PREFIX):
            continue  # one row for them all: `lvd.<Model>`
        assert f"`{schema}`" in table, schema
