"""The shipped Foxglove layout (docs/foxglove/lvd-nmpc.json): every panel is placed, and every topic
and plotted field it names is a channel of our logs with the schema the panel needs (the demo drive
of tests/bridge/record/test_live_view.py also checks each has messages in a real log)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bridge.record.json_records import RECORD_MODELS
from bridge.record.log_format import LATENCY_TOPIC, PERCEPTION_TOPIC, SOLVER_TOPIC, static_channels

LAYOUT = Path(__file__).resolve().parents[3] / "docs" / "foxglove" / "lvd-nmpc.json"
JSON_RECORD_TOPICS = {PERCEPTION_TOPIC: "lvd.Perception", SOLVER_TOPIC: "lvd.MpcStats", LATENCY_TOPIC: "lvd.Latency"}
PROTOBUF_NEEDED = {"Image": "foxglove.CompressedImage", "calibration": "foxglove.CameraCalibration"}


def load_layout() -> dict[str, Any]:
    layout: dict[str, Any] = json.loads(LAYOUT.read_text())
    return layout


def _leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def _schema_properties(topic: str) -> set[str]:
    spec = static_channels().get(topic)
    if spec is not None:
        assert spec.schema_encoding == "jsonschema", f"{topic} is not a JSON channel to plot"
        return set(json.loads(spec.schema_data)["properties"])
    return set(RECORD_MODELS[JSON_RECORD_TOPICS[topic]].model_json_schema()["properties"])


def layout_topics(layout: dict[str, Any]) -> dict[str, set[str]]:
    """Topic -> the fields the layout reads from it (empty: the whole message)."""
    known = set(static_channels()) | set(JSON_RECORD_TOPICS)
    out: dict[str, set[str]] = {}
    for config in layout["configById"].values():
        for topic in config.get("topics", {}):
            out.setdefault(topic, set())
        image = config.get("imageMode", {})
        for key in ("imageTopic", "calibrationTopic"):
            if key in image:
                out.setdefault(image[key], set())
        for key in ("topicToRender", "topicPath"):
            if key in config:
                out.setdefault(config[key], set())
        for series in config.get("paths", []):
            path = series["value"]
            topic = max((t for t in known if path.startswith(t + ".")), key=len, default=None)
            assert topic is not None, f"plot path {path} names no channel of the log"
            out.setdefault(topic, set()).add(path[len(topic) + 1 :])
    return out


def test_every_panel_is_placed() -> None:
    layout = load_layout()
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])


def test_every_topic_and_field_of_the_layout_is_in_the_log_format() -> None:
    layout = load_layout()
    channels = static_channels()
    topics = layout_topics(layout)
    assert {"/camera/front", "/camera/front/calibration", "/scene/plan", "/log", "/lvd/odometry"} <= set(topics)
    for topic, fields in topics.items():
        assert topic in channels or topic in JSON_RECORD_TOPICS, topic
        if fields:
            missing = fields - _schema_properties(topic)
            assert not missing, f"{topic}: no field(s) {sorted(missing)}"
    assert channels["/camera/front"].schema_name == PROTOBUF_NEEDED["Image"]
    assert channels["/camera/front/calibration"].schema_name == PROTOBUF_NEEDED["calibration"]
    for topic, config in layout["configById"]["3D!scene"]["topics"].items():
        assert channels[topic].message_encoding == "protobuf", (topic, config)
    assert channels["/log"].schema_name == "foxglove.Log"
