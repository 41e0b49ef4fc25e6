"""The messages on Zenoh and in the log: one pydantic model per message.

Conventions: SI units (m, s, rad, m/s); `stamp` is the source time in seconds since the UNIX
epoch (the sensor's clock for inputs, the producer's for outputs); `seq` counts up by one per
message of a stream, so a gap is a lost message. Non-finite numbers are rejected everywhere.
The wire format is in `bridge.wire.codec`.
"""

from __future__ import annotations

import enum
import itertools
from typing import Annotated, Any, ClassVar, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer, model_validator

NonNegative = Annotated[float, Field(ge=0.0)]
JPEG_SOI = b"\xff\xd8"  # JPEG start-of-image marker
JPEG_EOI = b"\xff\xd9"  # JPEG end-of-image marker


class Message(BaseModel):
    """Base of every message: frozen, no unknown fields, no NaN or inf."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    kind: ClassVar[int]  # wire type tag, unique per message class
    topic: ClassVar[str]  # key suffix after `lvd/<vehicle>/`

    stamp: float = Field(ge=0.0, description="source time, s since the UNIX epoch")
    seq: int = Field(ge=0, description="per-stream sequence number; gaps are losses")


class ImageEncoding(enum.StrEnum):
    JPEG = "jpeg"
    RGB8 = "rgb8"  # raw, row-major, 3 bytes per pixel


class CameraIntrinsics(BaseModel):
    """Pinhole intrinsics, pixels."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    fx: float = Field(gt=0.0)
    fy: float = Field(gt=0.0)
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()  # plumb-bob k1, k2, p1, p2, k3; empty = none


class CameraFrame(Message):
    """One front-camera image. `data` travels as raw bytes after the header, never as text."""

    kind: ClassVar[int] = 1
    topic: ClassVar[str] = "camera/front"

    frame_id: str = Field(default="camera_front", min_length=1)
    encoding: ImageEncoding = ImageEncoding.JPEG
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    intrinsics: CameraIntrinsics | None = None
    intrinsics_ref: str | None = Field(default=None, description="where the intrinsics are, when not inline")
    data: bytes = Field(repr=False)

    @model_validator(mode="after")
    def _check_image(self) -> Self:
        if self.encoding is ImageEncoding.RGB8:
            expected = self.width * self.height * 3
            if len(self.data) != expected:
                size = f"{self.width}x{self.height}"
                raise ValueError(f"rgb8 image of {size} needs {expected} bytes, got {len(self.data)}")
        elif not (self.data.startswith(JPEG_SOI) and self.data.endswith(JPEG_EOI)):
            raise ValueError("jpeg data must start with FFD8 and end with FFD9 (truncated or not a JPEG)")
        return self


class Sigma(BaseModel):
    """Standard deviations of an odometry estimate (zero-mean Gaussian noise, as the paper)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    x: NonNegative = 0.0  # m
    y: NonNegative = 0.0  # m
    heading: NonNegative = 0.0  # rad
    speed: NonNegative = 0.0  # m/s
    yaw_rate: NonNegative = 0.0  # rad/s


class Odometry(Message):
    """Vehicle state in the map frame."""

    kind: ClassVar[int] = 2
    topic: ClassVar[str] = "odometry"

    x: float  # m
    y: float  # m
    heading: float  # rad, counter-clockwise from the map x axis
    speed: float  # m/s, longitudinal
    yaw_rate: float  # rad/s
    sigma: Sigma = Sigma()


MAP_FIELDS = ("width", "speed_limit")  # the Waypoint's map data: left out of the JSON when unknown


class Waypoint(BaseModel):
    """One point of a route. The map data (`width`, `speed_limit`) is optional: a route without it
    (an older log or sender, a source with no map) encodes byte for byte as before it existed."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    x: float  # m, map frame
    y: float  # m, map frame
    s: NonNegative  # m, arc length from the route's start
    t: float | None = None  # s, planned time at this point, if the route is timed
    speed: NonNegative | None = None  # m/s, reference speed, if given
    width: float | None = Field(default=None, gt=0.0)  # m, drivable width edge to edge, centred on (x, y)
    speed_limit: float | None = Field(default=None, gt=0.0)  # m/s, the legal limit here

    @model_serializer(mode="wrap")
    def _without_unknown_map(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)
        for name in MAP_FIELDS:
            if out.get(name, 0.0) is None:
                del out[name]
        return out


class Route(Message):
    """The global reference route z_ref, sent on change. Each map field (`Waypoint.width`,
    `Waypoint.speed_limit`) is given on every waypoint or on none."""

    kind: ClassVar[int] = 3
    topic: ClassVar[str] = "route"

    route_id: str = Field(min_length=1)
    waypoints: tuple[Waypoint, ...] = Field(min_length=2)

    @model_validator(mode="after")
    def _check_arc_length(self) -> Self:
        s = [w.s for w in self.waypoints]
        if any(b < a for a, b in itertools.pairwise(s)):
            raise ValueError("waypoint arc length s must not decrease")
        for name in MAP_FIELDS:
            known = sum(getattr(w, name) is not None for w in self.waypoints)
            if 0 < known < len(self.waypoints):
                raise ValueError(f"waypoint {name} given on {known} of {len(self.waypoints)} waypoints: all or none")
        return self


class PathPoint(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    x: float  # m
    y: float  # m
    heading: float  # rad


class SolverStats(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    status: str  # OSQP status text, or "fallback"/"stop"
    iterations: int = Field(ge=0)
    solve_time_ms: NonNegative
    cost: float
    max_violation: NonNegative = 0.0  # largest constraint violation of the solution
    fallback: bool = False  # the shifted previous solution was used


class StateSample(BaseModel):
    """The vehicle state a control step used (odometry + the steering angle), for replay."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    stamp: float = Field(ge=0.0)  # s, source time of the odometry
    x: float  # m
    y: float  # m
    heading: float  # rad
    speed: float  # m/s
    yaw_rate: float = 0.0  # rad/s
    steer: float = 0.0  # front-wheel angle, rad


class Plan(Message):
    """One control step: the vision output (c, w), the paths and the MPC weights."""

    kind: ClassVar[int] = 4
    topic: ClassVar[str] = "plan"

    frame_stamp: float = Field(ge=0.0, description="stamp of the camera frame the vision output came from")
    curvature: float  # c, 1/m
    width: float = Field(ge=0.0, le=1.0)  # w, normalised traversable width
    desired_path: tuple[PathPoint, ...]  # z_d over [t+1, t+tau_o], map frame
    predicted_path: tuple[PathPoint, ...]  # the MPC's predicted states, map frame
    q_diag: tuple[float, ...]
    r_diag: tuple[float, ...]
    solver: SolverStats
    policy: str = ""  # lvd-nmpc, dwa-nmpc or pilotnet
    state: StateSample | None = None  # the input of this step
    steer_cmd: float = 0.0  # front-wheel angle requested, rad (before the safety envelope)
    speed_cmd: float = 0.0  # target speed requested, m/s (before the safety envelope)
    stop_requested: bool = False  # the controller asked for the minimum-risk stop
    note: str | None = None  # why it fell back or asked to stop


class InputHealth(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    alive: bool
    freq_ok: bool = True  # measured rate at least the configured fraction of the expected rate
    expected_hz: NonNegative | None = None  # None: an on-change input (the route)
    age_s: NonNegative | None = None  # since the last valid message; None = never
    rate_hz: NonNegative = 0.0
    rejected: int = Field(default=0, ge=0)  # invalid payloads
    dropped: int = Field(default=0, ge=0)  # stale samples dropped by a slow consumer


class CommandResult(BaseModel):
    """What the daemon did with one command on `lvd/<vehicle>/engage` (`lvd engage` waits for it)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    stamp: float = Field(ge=0.0)  # s since the UNIX epoch, when the daemon handled it
    key_id: str = ""  # the key it named ("" when it named none: unsigned, unreadable)
    counter: int = Field(default=0, ge=0)
    command: str = ""  # engage | disengage ("" when unreadable)
    outcome: Literal["accepted", "refused", "pending"]  # pending: an engage after re-arming the ECUs
    reason: str = ""  # refused: `<reason>: <detail>` (operator_commands.REFUSALS) or the supervisor's reasons


class Status(Message):
    """Daemon health, published at 1 Hz (and at once after each command on the engage key)."""

    kind: ClassVar[int] = 5
    topic: ClassVar[str] = "status"

    state: str  # engagement state name
    inputs: dict[str, InputHealth] = {}
    counters: dict[str, int] = {}
    latencies_ms: dict[str, NonNegative] = {}
    policy: str = ""
    reasons: tuple[str, ...] = ()  # why the daemon is degraded (empty when healthy)
    values: dict[str, float] = {}  # live values: speed (m/s), c (1/m), w, steer (rad), ...
    commands: tuple[CommandResult, ...] = ()  # the latest engage-key commands, newest last (left out when none)

    @model_serializer(mode="wrap")
    def _without_no_commands(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)
        if not out.get("commands", True):
            del out["commands"]
        return out


MESSAGE_TYPES: tuple[type[Message], ...] = (CameraFrame, Odometry, Route, Plan, Status)
TYPE_BY_KIND: dict[int, type[Message]] = {t.kind: t for t in MESSAGE_TYPES}
assert len(TYPE_BY_KIND) == len(MESSAGE_TYPES), "message kinds must be unique"


def key_expr(vehicle: str, message_type: type[Message]) -> str:
    """The Zenoh key of a message stream: `lvd/<vehicle>/<topic>`."""
    if not vehicle or any(c in vehicle for c in "/*$?#"):
        raise ValueError(f"vehicle name {vehicle!r} must be a non-empty Zenoh key chunk")
    return f"lvd/{vehicle}/{message_type.topic}"
