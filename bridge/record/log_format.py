"""The MCAP log format: every channel, schema and encoding of the log, in one place.

The writer (`bridge.record.log_writer`) and the reader (`replay.log.reader`) both take their channels,
schemas and conversions from here, so the two cannot drift apart.

A log is a set of MCAP files with the header profile `PROFILE` and a metadata record named
`FORMAT_METADATA` whose `format_version` is `FORMAT_VERSION`. Bump `FORMAT_VERSION` on any change
a reader of the previous version would misread (a renamed topic, a changed schema, a changed
pairing rule); the reader refuses other versions with a clear error.

Channels (see `channel_table()` for the whole list):
- our messages as JSON with a JSON Schema generated from the pydantic model (`/lvd/<topic>`); the
  camera channel carries the frame's metadata only, its bytes are on the image channel;
- Foxglove's well-known protobuf schemas for images, poses, transforms and paths, so Foxglove
  shows a log with no plug-in;
- raw CAN frames (`/can/tx`, `/can/rx`, python-can's field names), decoded DBC signals (one
  channel per DBC frame), events and any further JSON channel (`write_json`).

Sequence numbers: every message carries its stream's sequence number (MCAP `sequence`, counting
from 1, +1 per message): a gap is a lost message, whether lost to a full queue or a crash. The
channels derived from one message (the camera metadata and its image; odometry, its pose and its
transform; the plan and its two paths) carry the sequence number of that message, which is how
the reader pairs a camera frame's metadata with its image.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any, Final

import can
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set
from pydantic import BaseModel

from bridge.wire.messages import (
    CameraFrame,
    ImageEncoding,
    Message,
    Odometry,
    PathPoint,
    Plan,
    Route,
    Status,
)
from vehicle.can_db import database

FORMAT_VERSION: Final = 1
PROFILE: Final = "lvd-nmpc"  # MCAP header profile of every log file
FORMAT_METADATA: Final = "lvd-nmpc"  # metadata record: format_version, software_version, run, part
CONFIG_METADATA: Final = "config"  # {"json": <the daemon's configuration as JSON>}
VEHICLE_METADATA: Final = "vehicle"  # VehicleParams fields, one key each
MODEL_METADATA: Final = "model"  # {"weights_hash": ...}, when given
RECOVERY_METADATA: Final = "lvd-nmpc.recovered"  # added by `recover_log`

MAP_FRAME: Final = "map"
BASE_FRAME: Final = "base_link"

TOPIC_PREFIX: Final = "/lvd/"
IMAGE_TOPIC: Final = "/camera/front"  # foxglove.CompressedImage (JPEG frames)
RAW_IMAGE_TOPIC: Final = "/camera/front/raw"  # foxglove.RawImage (rgb8 frames)
POSE_TOPIC: Final = "/odometry/pose"
TF_TOPIC: Final = "/tf"
DESIRED_PATH_TOPIC: Final = "/plan/desired_path"
PREDICTED_PATH_TOPIC: Final = "/plan/predicted_path"
CAN_TX_TOPIC: Final = "/can/tx"
CAN_RX_TOPIC: Final = "/can/rx"
CAN_DECODED_PREFIX: Final = "/can/decoded/"
EVENTS_TOPIC: Final = "/events"
SOLVER_TOPIC: Final = "/mpc/solver"  # reserved for MPC solve statistics (via `write_json`)
PERCEPTION_TOPIC: Final = "/perception"  # per camera frame: the state it used and the vision output
LATENCY_TOPIC: Final = "/latency"  # per camera frame that reached CAN: the stage latencies
# the scene (bridge.record.scene): derived on the writer thread from the records above
SCENE_MAP_TOPIC: Final = "/scene/map"  # foxglove.SceneUpdate: route and road edges
SCENE_PLAN_TOPIC: Final = "/scene/plan"  # desired and predicted trajectories, vehicle footprint
SCENE_DETECTED_TOPIC: Final = "/scene/obstacles/detected"  # the policy's obstacles
SCENE_TRUTH_TOPIC: Final = "/scene/obstacles/true"  # the simulator's obstacles (sim runs)
SCENE_CANDIDATES_TOPIC: Final = "/scene/candidates"  # LVD-NMPC's candidate trajectories, the driven one highlighted
CALIBRATION_TOPIC: Final = "/camera/front/calibration"  # foxglove.CameraCalibration
TF_STATIC_TOPIC: Final = "/tf_static"  # foxglove.FrameTransform base_link -> camera_front
LOG_TOPIC: Final = "/log"  # foxglove.Log: /events for Foxglove's Log panel
CAMERA_FRAME: Final = "camera_front"

EVENT_LEVELS: Final = ("debug", "info", "warning", "error")


class LogFormatError(Exception):
    """A file that is not a log of this format, or of another version of it."""


@dataclass(frozen=True)
class ChannelSpec:
    """One MCAP channel with its schema."""

    topic: str
    message_encoding: str  # "json" | "protobuf"
    schema_name: str
    schema_encoding: str  # "jsonschema" | "protobuf"
    schema_data: bytes


def json_channel(topic: str, schema_name: str, schema: Mapping[str, Any]) -> ChannelSpec:
    """A JSON channel whose schema is the JSON Schema `schema`."""
    data = json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()
    return ChannelSpec(topic, MessageEncoding.JSON, schema_name, SchemaEncoding.JSONSchema, data)


def protobuf_channel(topic: str, message_class: Any) -> ChannelSpec:
    """A protobuf channel whose schema is the FileDescriptorSet of `message_class`."""
    fds = build_file_descriptor_set(message_class).SerializeToString()
    return ChannelSpec(
        topic, MessageEncoding.Protobuf, message_class.DESCRIPTOR.full_name, SchemaEncoding.Protobuf, fds
    )


# --- our messages (JSON) ----------------------------------------------------------------------


def lvd_topic(message_type: type[Message]) -> str:
    """The log topic of one of our message streams: `/lvd/<topic>`."""
    return TOPIC_PREFIX + message_type.topic


def model_schema(message_type: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema embedded for a message type (the camera's without its image bytes)."""
    schema = message_type.model_json_schema()
    if message_type is CameraFrame:
        schema["properties"].pop("data")
        schema["required"] = [name for name in schema["required"] if name != "data"]
        schema["description"] = (
            f"{schema.get('description', '')} The image bytes are on {IMAGE_TOPIC} (jpeg) or "
            f"{RAW_IMAGE_TOPIC} (rgb8), with the same MCAP sequence number."
        ).strip()
    return schema


def model_schema_name(message_type: type[Message]) -> str:
    return f"lvd.{message_type.__name__}"


MESSAGE_TYPES: Final[tuple[type[Message], ...]] = (CameraFrame, Odometry, Route, Plan, Status)
TYPE_BY_TOPIC: Final[dict[str, type[Message]]] = {lvd_topic(t): t for t in MESSAGE_TYPES}
TYPE_BY_SCHEMA: Final[dict[str, type[Message]]] = {model_schema_name(t): t for t in MESSAGE_TYPES}


def encode_model(message: Message) -> bytes:
    """The JSON payload of one of our messages (a camera frame without its bytes)."""
    if isinstance(message, CameraFrame):
        return message.model_dump_json(exclude={"data"}).encode()
    return message.model_dump_json().encode()


def decode_model(message_type: type[Message], payload: bytes) -> Message:
    """The inverse of `encode_model` for every type but CameraFrame (see `decode_camera`)."""
    return message_type.model_validate_json(payload)


def decode_camera(meta_payload: bytes, image: CompressedImage | RawImage) -> CameraFrame:
    """A camera frame from its metadata record and its image record."""
    fields = json.loads(meta_payload)
    fields["data"] = bytes(image.data)
    return CameraFrame.model_validate(fields)


# --- Foxglove well-known schemas (protobuf) ---------------------------------------------------


def _timestamp(stamp: float) -> Timestamp:
    ns = seconds_to_ns(stamp)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def seconds_to_ns(stamp: float) -> int:
    """A source stamp (s since the epoch) as MCAP nanoseconds (clamped to the uint64 range)."""
    if not math.isfinite(stamp) or stamp <= 0.0:
        return 0
    return min(round(stamp * 1e9), 2**64 - 1)


def _pose(x: float, y: float, heading: float, pose: Pose) -> None:
    # z and the quaternion's x, y stay at proto3's default 0; one attribute lookup per submessage:
    # 2.4x faster, the same bytes (the writer encodes two 31-pose paths per control step)
    position, orientation = pose.position, pose.orientation
    position.x = x
    position.y = y
    orientation.z = math.sin(heading / 2.0)
    orientation.w = math.cos(heading / 2.0)


def image_message(frame: CameraFrame) -> tuple[str, CompressedImage | RawImage]:
    """The Foxglove image of a camera frame and its topic."""
    if frame.encoding is ImageEncoding.RGB8:
        raw = RawImage(
            timestamp=_timestamp(frame.stamp),
            frame_id=frame.frame_id,
            width=frame.width,
            height=frame.height,
            encoding="rgb8",
            step=frame.width * 3,
            data=frame.data,
        )
        return RAW_IMAGE_TOPIC, raw
    return IMAGE_TOPIC, CompressedImage(
        timestamp=_timestamp(frame.stamp), frame_id=frame.frame_id, data=frame.data, format="jpeg"
    )


def pose_message(odometry: Odometry) -> PoseInFrame:
    message = PoseInFrame(timestamp=_timestamp(odometry.stamp), frame_id=MAP_FRAME)
    _pose(odometry.x, odometry.y, odometry.heading, message.pose)
    return message


def transform_message(odometry: Odometry) -> FrameTransform:
    """map -> base_link from the odometry."""
    message = FrameTransform(timestamp=_timestamp(odometry.stamp), parent_frame_id=MAP_FRAME, child_frame_id=BASE_FRAME)
    message.translation.x = odometry.x
    message.translation.y = odometry.y
    message.rotation.z = math.sin(odometry.heading / 2.0)
    message.rotation.w = math.cos(odometry.heading / 2.0)
    return message


def path_message(stamp: float, points: tuple[PathPoint, ...]) -> PosesInFrame:
    message = PosesInFrame(timestamp=_timestamp(stamp), frame_id=MAP_FRAME)
    for point in points:
        _pose(point.x, point.y, point.heading, message.poses.add())
    return message


# --- CAN --------------------------------------------------------------------------------------

CAN_FRAME_SCHEMA: Final[dict[str, Any]] = {
    "title": "CanFrame",
    "description": "A raw CAN frame with python-can's field names; data is hex.",
    "type": "object",
    "properties": {
        "timestamp": {"type": "number", "description": "python-can timestamp, s"},
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "payload as hex"},
        "is_rx": {"type": "boolean"},
    },
    "required": [
        "timestamp",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "dlc",
        "data",
        "is_rx",
    ],
    "additionalProperties": False,
}


def can_topic(is_rx: bool) -> str:
    return CAN_RX_TOPIC if is_rx else CAN_TX_TOPIC


def can_fields(message: can.Message) -> dict[str, Any]:
    """A snapshot of a python-can frame as the JSON object of `CAN_FRAME_SCHEMA`."""
    return {
        "timestamp": float(message.timestamp),
        "arbitration_id": int(message.arbitration_id),
        "is_extended_id": bool(message.is_extended_id),
        "is_remote_frame": bool(message.is_remote_frame),
        "is_error_frame": bool(message.is_error_frame),
        "dlc": int(message.dlc),
        "data": bytes(message.data).hex(),
        "is_rx": bool(message.is_rx),
    }


def decode_can(payload: bytes) -> can.Message:
    fields = json.loads(payload)
    fields["data"] = bytes.fromhex(fields["data"])
    return can.Message(**fields)


def decoded_topic(frame_name: str) -> str:
    return CAN_DECODED_PREFIX + frame_name


@cache
def decoded_channels() -> dict[str, ChannelSpec]:
    """One channel per DBC frame: signal name -> physical value (scaled, choices as numbers)."""
    channels: dict[str, ChannelSpec] = {}
    for frame in database().messages:
        properties: dict[str, Any] = {}
        for signal in frame.signals:
            prop: dict[str, Any] = {"type": "number"}
            notes = []
            if signal.unit:
                notes.append(f"unit {signal.unit}")
            if signal.choices:
                notes.append(", ".join(f"{value}={name}" for value, name in signal.choices.items()))
            if notes:
                prop["description"] = "; ".join(notes)
            if signal.minimum is not None:
                prop["minimum"] = signal.minimum
            if signal.maximum is not None:
                prop["maximum"] = signal.maximum
            properties[signal.name] = prop
        schema = {
            "title": frame.name,
            "description": f"Signals of DBC frame {frame.name} (ID 0x{frame.frame_id:X}), physical values",
            "type": "object",
            "properties": properties,
            "additionalProperties": False,
        }
        channels[frame.name] = json_channel(decoded_topic(frame.name), f"lvd.can.{frame.name}", schema)
    return channels


def decode_can_frame(arbitration_id: int, data: bytes) -> tuple[str, dict[str, float | int]] | None:
    """The DBC frame name and physical signal values of a raw frame; None if the DBC lacks it.

    Raises ValueError (or cantools' errors) when the DBC knows the ID but the data does not decode.
    """
    try:
        frame = database().get_message_by_frame_id(arbitration_id)
    except KeyError:
        return None
    values = frame.decode(data, decode_choices=False, scaling=True)
    if not isinstance(values, dict):
        raise ValueError(f"{frame.name} decodes to {type(values).__name__}, not signals")
    return str(frame.name), {str(k): v for k, v in values.items() if isinstance(v, int | float)}


# --- events and generic JSON ------------------------------------------------------------------

EVENT_SCHEMA: Final[dict[str, Any]] = {
    "title": "Event",
    "description": "Something worth noting in the log: drops, faults, state changes.",
    "type": "object",
    "properties": {
        "level": {"type": "string", "enum": list(EVENT_LEVELS)},
        "source": {"type": "string", "description": "who reports it, e.g. 'log' or 'can'"},
        "text": {"type": "string"},
        "data": {"type": "object", "description": "optional machine-readable details"},
    },
    "required": ["level", "source", "text"],
    "additionalProperties": False,
}

GENERIC_JSON_SCHEMA: Final[dict[str, Any]] = {"type": "object"}


def encode_json(payload: Mapping[str, Any]) -> bytes:
    """Compact JSON; NaN and inf are refused (JSON has neither)."""
    return json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_json_default).encode()


def _json_default(value: object) -> Any:
    if isinstance(value, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(value)).decode()
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


# --- the channel table ------------------------------------------------------------------------


@cache
def static_channels() -> dict[str, ChannelSpec]:
    """Every channel with a fixed schema, by topic, in registration order."""
    specs = [json_channel(lvd_topic(t), model_schema_name(t), model_schema(t)) for t in MESSAGE_TYPES]
    specs += [
        protobuf_channel(IMAGE_TOPIC, CompressedImage),
        protobuf_channel(RAW_IMAGE_TOPIC, RawImage),
        protobuf_channel(POSE_TOPIC, PoseInFrame),
        protobuf_channel(TF_TOPIC, FrameTransform),
        protobuf_channel(DESIRED_PATH_TOPIC, PosesInFrame),
        protobuf_channel(PREDICTED_PATH_TOPIC, PosesInFrame),
        json_channel(CAN_TX_TOPIC, "lvd.CanFrame", CAN_FRAME_SCHEMA),
        json_channel(CAN_RX_TOPIC, "lvd.CanFrame", CAN_FRAME_SCHEMA),
        json_channel(EVENTS_TOPIC, "lvd.Event", EVENT_SCHEMA),
        protobuf_channel(LOG_TOPIC, Log),
        protobuf_channel(CALIBRATION_TOPIC, CameraCalibration),
        protobuf_channel(TF_STATIC_TOPIC, FrameTransform),
        protobuf_channel(SCENE_MAP_TOPIC, SceneUpdate),
        protobuf_channel(SCENE_PLAN_TOPIC, SceneUpdate),
        protobuf_channel(SCENE_DETECTED_TOPIC, SceneUpdate),
        protobuf_channel(SCENE_TRUTH_TOPIC, SceneUpdate),
        protobuf_channel(SCENE_CANDIDATES_TOPIC, SceneUpdate),
    ]
    specs += list(decoded_channels().values())
    return {spec.topic: spec for spec in specs}


def channel_table() -> list[tuple[str, str, str, str]]:
    """(topic, message encoding, schema encoding, schema name) of every fixed channel."""
    return [(s.topic, s.message_encoding, s.schema_encoding, s.schema_name) for s in static_channels().values()]


__all__ = [
    "BASE_FRAME",
    "CALIBRATION_TOPIC",
    "CAMERA_FRAME",
    "CAN_DECODED_PREFIX",
    "CAN_FRAME_SCHEMA",
    "CAN_RX_TOPIC",
    "CAN_TX_TOPIC",
    "CONFIG_METADATA",
    "DESIRED_PATH_TOPIC",
    "EVENTS_TOPIC",
    "EVENT_LEVELS",
    "EVENT_SCHEMA",
    "FORMAT_METADATA",
    "FORMAT_VERSION",
    "GENERIC_JSON_SCHEMA",
    "IMAGE_TOPIC",
    "LATENCY_TOPIC",
    "LOG_TOPIC",
    "MAP_FRAME",
    "MESSAGE_TYPES",
    "MODEL_METADATA",
    "PERCEPTION_TOPIC",
    "POSE_TOPIC",
    "PREDICTED_PATH_TOPIC",
    "PROFILE",
    "RAW_IMAGE_TOPIC",
    "RECOVERY_METADATA",
    "SCENE_CANDIDATES_TOPIC",
    "SCENE_DETECTED_TOPIC",
    "SCENE_MAP_TOPIC",
    "SCENE_PLAN_TOPIC",
    "SCENE_TRUTH_TOPIC",
    "SOLVER_TOPIC",
    "TF_STATIC_TOPIC",
    "TF_TOPIC",
    "TYPE_BY_SCHEMA",
    "TYPE_BY_TOPIC",
    "VEHICLE_METADATA",
    "ChannelSpec",
    "LogFormatError",
    "can_fields",
    "can_topic",
    "channel_table",
    "decode_camera",
    "decode_can",
    "decode_can_frame",
    "decode_model",
    "decoded_channels",
    "decoded_topic",
    "encode_json",
    "encode_model",
    "image_message",
    "json_channel",
    "lvd_topic",
    "model_schema",
    "model_schema_name",
    "path_message",
    "pose_message",
    "protobuf_channel",
    "seconds_to_ns",
    "static_channels",
    "transform_message",
]
