"""The scene channels of the log: what Foxglove's 3-D and Image panels draw (pure message builders
plus `SceneMirror`, the writer thread's state that decides when each is written).

Derived on the log writer's thread from the records it writes anyway, so the daemon's control path
does no extra work:
- `/scene/map` (`foxglove.SceneUpdate`, frame `map`): the route's centreline and, where the route
  carries widths, its road edges; on change and every `MAP_REFRESH_S` with the plans (the daemon
  logs a route on change only: a live viewer that joins later, or Foxglove seeking, gets it again);
- `/scene/plan`: the desired trajectory (the chosen candidate / z_d), the MPC's predicted
  trajectory (map) and the vehicle footprint (base_link), from a plan at most every `PLAN_PERIOD_S`;
- `/scene/candidates`: LVD-NMPC's candidate trajectories, the driven one highlighted, coloured by
  their scores (`bridge.record.scene_candidates`; from `/mpc/solver` and `/perception` records);
- `/scene/obstacles/detected`: the obstacles the policy believes in (DWA-NMPC's tracked circles
  from `/perception`), red; `/scene/obstacles/true`: the simulator's truth (`write_scene_truth`), grey;
- `/camera/front/calibration` (`foxglove.CameraCalibration`) with each camera frame that carries
  intrinsics (the same sequence number), and `/tf_static` base_link -> camera_front (the mount)
  every `STATIC_TF_PERIOD_S`, so the Image panel overlays the 3-D entities on the camera;
- `/log` (`foxglove.Log`): every `/events` record (same sequence number), for Foxglove's Log panel.

The scene channels derived at a reduced rate count their own sequence numbers (a skipped plan is
not a lost message). Throttling is on log time, so a re-run with the same log times gives the same.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp
from scipy.spatial.transform import Rotation

from bridge.record.log_format import (
    BASE_FRAME,
    CALIBRATION_TOPIC,
    LOG_TOPIC,
    MAP_FRAME,
    PERCEPTION_TOPIC,
    SCENE_CANDIDATES_TOPIC,
    SCENE_DETECTED_TOPIC,
    SCENE_MAP_TOPIC,
    SCENE_PLAN_TOPIC,
    SCENE_TRUTH_TOPIC,
    SOLVER_TOPIC,
    TF_STATIC_TOPIC,
    seconds_to_ns,
)
from bridge.record.scene_candidates import CANDIDATES_PERIOD_S, candidates_scene
from bridge.wire.messages import CameraFrame, Message, PathPoint, Plan, Route
from perception.candidates import CandidateSettings
from vehicle.camera import CameraGeometry
from vehicle.params import VehicleParams

Record = tuple[str, int, int, bytes]  # topic, sequence, publish time (ns), payload
RGBA = tuple[float, float, float, float]
Box = tuple[float, float, float, float, float, float]  # x, y (m, map), heading (rad), length, width, height (m)

MAP_REFRESH_S: Final = 5.0  # s of log time between repeats of an unchanged map
PLAN_PERIOD_S: Final = 0.1  # s: the plan scene at 10 Hz of the 50 Hz plans (log size)
DETECTED_PERIOD_S: Final = 0.1  # s: detected obstacles at 10 Hz of the per-frame perception records
STATIC_TF_PERIOD_S: Final = 1.0  # s between repeats of the camera mount transform
DETECTED_LIFETIME_S: Final = 0.5  # s a detection stays drawn without a newer one
HEIGHT_PER_LENGTH: Final = 0.31  # vehicle and detected-obstacle height per vehicle length (1.48 m on a car)

# RGBA, 0..1
ROUTE_COLOUR: Final = (1.0, 1.0, 1.0, 0.8)
EDGE_COLOUR: Final = (1.0, 0.85, 0.1, 1.0)
DESIRED_COLOUR: Final = (0.1, 0.9, 0.2, 1.0)
PREDICTED_COLOUR: Final = (0.2, 0.5, 1.0, 1.0)
VEHICLE_COLOUR: Final = (0.9, 0.9, 0.95, 0.5)
DETECTED_COLOUR: Final = (1.0, 0.2, 0.1, 0.6)
TRUTH_COLOUR: Final = (0.6, 0.6, 0.6, 0.5)

# foxglove.Log levels of our event levels
LOG_LEVELS: Final[dict[str, Log.Level.ValueType]] = {
    "debug": Log.DEBUG,
    "info": Log.INFO,
    "warning": Log.WARNING,
    "error": Log.ERROR,
}


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _colour(target: Color, rgba: RGBA) -> None:
    target.r, target.g, target.b, target.a = rgba


def _entity(update: SceneUpdate, entity_id: str, frame: str, stamp_ns: int) -> SceneEntity:
    entity: SceneEntity = update.entities.add(id=entity_id, frame_id=frame)
    entity.timestamp.CopyFrom(_stamp(stamp_ns))
    return entity


def _line(entity: SceneEntity, xy: Iterable[Sequence[float]], rgba: RGBA, width: float) -> None:
    line = entity.lines.add(type=LinePrimitive.LINE_STRIP, thickness=width)
    line.pose.orientation.w = 1.0
    _colour(line.color, rgba)
    for x, y, *_ in xy:
        point = line.points.add()
        point.x, point.y = x, y


def _heading_quaternion(target: Any, heading: float) -> None:
    target.z = math.sin(heading / 2.0)
    target.w = math.cos(heading / 2.0)


# --- builders ---------------------------------------------------------------------------------


def map_scene(route: Route, stamp_ns: int, line_width: float) -> SceneUpdate:
    """The route's centreline and its road edges (where the waypoints carry widths), in `map`."""
    update = SceneUpdate()
    entity = _entity(update, "map/route", MAP_FRAME, stamp_ns)
    entity.metadata.add(key="route_id", value=route.route_id)
    xy = np.array([(w.x, w.y) for w in route.waypoints], dtype=float)
    _line(entity, xy.tolist(), ROUTE_COLOUR, line_width)
    widths = [w.width for w in route.waypoints]
    if all(w is not None for w in widths):
        tangent = np.gradient(xy, axis=0)
        norm = np.hypot(tangent[:, 0], tangent[:, 1])
        norm[norm == 0.0] = 1.0
        normal = np.stack((-tangent[:, 1], tangent[:, 0]), axis=1) / norm[:, None]  # left of the direction
        half = 0.5 * np.array(widths, dtype=float)[:, None]
        _line(entity, (xy + half * normal).tolist(), EDGE_COLOUR, line_width)
        _line(entity, (xy - half * normal).tolist(), EDGE_COLOUR, line_width)
    return update


def _path(entity: SceneEntity, points: tuple[PathPoint, ...], rgba: RGBA, width: float) -> None:
    if points:
        _line(entity, ((p.x, p.y) for p in points), rgba, width)


def plan_scene(plan: Plan, params: VehicleParams | None) -> SceneUpdate:
    """The plan's desired and predicted trajectories (map) and the vehicle footprint (base_link)."""
    stamp_ns = seconds_to_ns(plan.stamp)
    update = SceneUpdate()
    width = 0.03 * (params.length if params is not None else 4.77)  # m: 14 cm on a car
    desired = _entity(update, "plan/desired", MAP_FRAME, stamp_ns)
    desired.metadata.add(key="policy", value=plan.policy)
    _path(desired, plan.desired_path, DESIRED_COLOUR, width)
    _path(_entity(update, "plan/predicted", MAP_FRAME, stamp_ns), plan.predicted_path, PREDICTED_COLOUR, width)
    if params is not None:
        footprint = _entity(update, "vehicle/footprint", BASE_FRAME, stamp_ns)
        footprint.frame_locked = True  # moves with base_link between plans
        height = HEIGHT_PER_LENGTH * params.length
        cube = footprint.cubes.add()
        cube.pose.position.z = 0.5 * height  # base_link is on the ground under the centre of mass
        cube.pose.orientation.w = 1.0
        cube.size.x, cube.size.y, cube.size.z = params.length, params.width, height
        _colour(cube.color, VEHICLE_COLOUR)
    return update


def detected_scene(obstacles: Sequence[Sequence[float]], stamp_ns: int, height: float) -> SceneUpdate:
    """The policy's obstacles, [K, 3] circles (x, y, radius; m, map), as cylinders; none: an empty entity."""
    update = SceneUpdate()
    entity = _entity(update, "obstacles/detected", MAP_FRAME, stamp_ns)
    entity.lifetime.CopyFrom(Duration(nanos=int(DETECTED_LIFETIME_S * 1e9)))
    for x, y, radius, *_ in obstacles:
        cylinder = entity.cylinders.add(bottom_scale=1.0, top_scale=1.0)
        cylinder.pose.position.x, cylinder.pose.position.y, cylinder.pose.position.z = x, y, 0.5 * height
        cylinder.pose.orientation.w = 1.0
        cylinder.size.x = cylinder.size.y = 2.0 * radius
        cylinder.size.z = height
        _colour(cylinder.color, DETECTED_COLOUR)
    return update


def truth_scene(boxes: Sequence[Box], stamp_ns: int) -> SceneUpdate:
    """The simulator's obstacles (oriented boxes on the ground), as cubes in `map`."""
    update = SceneUpdate()
    entity = _entity(update, "obstacles/true", MAP_FRAME, stamp_ns)
    for x, y, heading, length, width, height in boxes:
        cube = entity.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = x, y, 0.5 * height
        _heading_quaternion(cube.pose.orientation, heading)
        cube.size.x, cube.size.y, cube.size.z = length, width, height
        _colour(cube.color, TRUTH_COLOUR)
    return update


def calibration_message(frame: CameraFrame) -> CameraCalibration | None:
    """The pinhole calibration of a camera frame (None when it carries no intrinsics)."""
    k = frame.intrinsics
    if k is None:
        return None
    message = CameraCalibration(
        frame_id=frame.frame_id,
        width=frame.width,
        height=frame.height,
        distortion_model="plumb_bob" if k.distortion else "",
        D=list(k.distortion),
        K=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )
    message.timestamp.CopyFrom(_stamp(seconds_to_ns(frame.stamp)))
    return message


def camera_transform(params: VehicleParams, frame_id: str, stamp_ns: int) -> FrameTransform:
    """base_link -> the camera (its optical frame: x right, y down, z forward) from the vehicle's mount."""
    geometry = CameraGeometry.for_vehicle(params)
    m = geometry.axes.T  # columns: the camera's axes in base_link, i.e. camera -> base_link
    message = FrameTransform(parent_frame_id=BASE_FRAME, child_frame_id=frame_id)
    message.timestamp.CopyFrom(_stamp(stamp_ns))
    message.translation.x, message.translation.z = geometry.mount.forward, geometry.mount.height
    x, y, z, w = Rotation.from_matrix(m).as_quat()
    r = message.rotation
    r.x, r.y, r.z, r.w = float(x), float(y), float(z), float(w)
    return message


def log_message(event: Mapping[str, Any], log_time_ns: int) -> Log:
    """An `/events` record as a `foxglove.Log` (name = its source)."""
    message = Log(level=LOG_LEVELS.get(str(event.get("level")), Log.UNKNOWN), message=str(event.get("text", "")))
    message.name = str(event.get("source", ""))
    message.timestamp.CopyFrom(_stamp(log_time_ns))
    return message


# --- when to write them -----------------------------------------------------------------------


class SceneMirror:
    """The writer thread's scene state: which scene records an item adds, and when (writer thread only)."""

    def __init__(self, params: VehicleParams | None, candidates: CandidateSettings | None = None) -> None:
        """`candidates`: the LVD policy's candidate settings (None: no `/scene/candidates`)."""
        self.params = params
        self.candidates = candidates
        self._route_xy: np.ndarray[Any, Any] | None = None  # the last route's points, for the candidates
        self._scores: Sequence[float] | None = None  # the last frame's candidate scores
        scale = params.length if params is not None else 4.77
        self._line_width = 0.03 * scale  # m
        self._obstacle_height = HEIGHT_PER_LENGTH * scale
        self._sequences: collections.Counter[str] = collections.Counter()
        self._last: dict[str, int] = {}  # topic -> log time (ns) of its last record
        self._map_key: tuple[Any, ...] | None = None
        self._route: Route | None = None  # the last route, repeated with the plans (a route comes on change only)
        self._detected_shown = False
        self._mounts: dict[str, FrameTransform] = {}  # camera frame id -> base_link -> camera transform

    def _due(self, topic: str, log_time: int, period_s: float) -> bool:
        last = self._last.get(topic)
        return last is None or log_time - last >= period_s * 1e9 or log_time < last

    def _record(self, topic: str, log_time: int, publish: int, payload: bytes) -> Record:
        self._sequences[topic] += 1
        self._last[topic] = log_time
        return topic, self._sequences[topic], publish, payload

    def for_message(self, message: Message, sequence: int, log_time: int) -> list[Record]:
        """The scene records one of our messages adds (after its own records)."""
        publish = seconds_to_ns(message.stamp)
        if isinstance(message, CameraFrame):
            out = []
            calibration = calibration_message(message)
            if calibration is not None:
                out.append((CALIBRATION_TOPIC, sequence, publish, calibration.SerializeToString()))
            if self.params is not None and self._due(TF_STATIC_TOPIC, log_time, STATIC_TF_PERIOD_S):
                tf = self._mounts.get(message.frame_id)
                if tf is None:  # the mount is fixed: computed once per camera (0.2 ms)
                    tf = self._mounts[message.frame_id] = camera_transform(self.params, message.frame_id, 0)
                tf.timestamp.CopyFrom(_stamp(publish))
                out.append(self._record(TF_STATIC_TOPIC, log_time, publish, tf.SerializeToString()))
            return out
        if isinstance(message, Plan):
            if not self._due(SCENE_PLAN_TOPIC, log_time, PLAN_PERIOD_S):
                return []
            update = plan_scene(message, self.params)
            out = [self._record(SCENE_PLAN_TOPIC, log_time, publish, update.SerializeToString())]
            if self._route is not None and self._due(SCENE_MAP_TOPIC, log_time, MAP_REFRESH_S):
                out += self._map(self._route, log_time)  # for a viewer that joined later, and for seeking
            return out
        if isinstance(message, Route):
            key = (message.route_id, message.waypoints)
            if message is not self._route:
                self._route_xy = np.array([(w.x, w.y) for w in message.waypoints], dtype=float)
            self._route = message
            if key == self._map_key and not self._due(SCENE_MAP_TOPIC, log_time, MAP_REFRESH_S):
                return []
            self._map_key = key
            return self._map(message, log_time)
        return []

    def _map(self, route: Route, log_time: int) -> list[Record]:
        update = map_scene(route, log_time, self._line_width)
        return [self._record(SCENE_MAP_TOPIC, log_time, log_time, update.SerializeToString())]

    def for_json(self, topic: str, payload: Mapping[str, Any], log_time: int) -> list[Record]:
        """The detected obstacles of a `/perception` record (10 Hz, and once more when they go);
        the candidates of an `/mpc/solver` record (`CANDIDATES_PERIOD_S`)."""
        if topic == SOLVER_TOPIC:
            return self._candidates(payload, log_time)
        if topic != PERCEPTION_TOPIC:
            return []
        self._scores = payload.get("scores")
        obstacles = payload.get("obstacles") or []
        if not obstacles and not self._detected_shown:
            return []
        if obstacles and not self._due(SCENE_DETECTED_TOPIC, log_time, DETECTED_PERIOD_S):
            return []
        self._detected_shown = bool(obstacles)
        stamp = seconds_to_ns(float(payload.get("frame_stamp", 0.0))) or log_time
        update = detected_scene(obstacles, stamp, self._obstacle_height)
        return [self._record(SCENE_DETECTED_TOPIC, log_time, stamp, update.SerializeToString())]

    def _candidates(self, payload: Mapping[str, Any], log_time: int) -> list[Record]:
        drive = payload.get("candidate")
        if (
            drive is None
            or self.candidates is None
            or self.params is None
            or self._route_xy is None
            or len(self._route_xy) < 2
            or not self._due(SCENE_CANDIDATES_TOPIC, log_time, CANDIDATES_PERIOD_S)
        ):
            return []
        stamp = seconds_to_ns(float(payload.get("stamp", 0.0))) or log_time
        try:
            update = candidates_scene(
                self._route_xy, drive, self._scores, self.params, self.candidates, stamp, self._line_width
            )
        except (ValueError, KeyError, TypeError):  # a record these settings do not fit: no scene, the log goes on
            return []
        return [self._record(SCENE_CANDIDATES_TOPIC, log_time, stamp, update.SerializeToString())]

    def for_event(self, event: Mapping[str, Any], sequence: int, log_time: int) -> Record:
        return LOG_TOPIC, sequence, log_time, log_message(event, log_time).SerializeToString()

    def for_truth(self, boxes: Sequence[Box], stamp_ns: int, log_time: int) -> Record:
        return self._record(SCENE_TRUTH_TOPIC, log_time, stamp_ns, truth_scene(boxes, stamp_ns).SerializeToString())
