"""The daemon's configuration: one pydantic settings model, from a file, the environment and the CLI.

Precedence (highest first): CLI overrides (`--set key.sub=value` and the named flags), the
environment (`LVD_<SECTION>__<KEY>`, e.g. `LVD_CAN__CHANNEL=vcan0`, `LVD_POLICY=dwa-nmpc`), the
config file (TOML or JSON, `--config FILE`), the defaults. Validated once at start-up; an error
names the key, the value and what was expected (`ConfigError`). The defaults are the embedded
demo configuration: loopback Zenoh, python-can's virtual bus, the shipped weights.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from bridge.can.bus import CanSettings
from bridge.daemon.perception_process import PerceptionSpec
from bridge.record.live_view import DEFAULT_ENDPOINT as LIVE_VIEW_ENDPOINT
from bridge.record.live_view import DEFAULT_NICE as LIVE_VIEW_NICE
from bridge.record.live_view import parse_endpoint
from bridge.wire.signed import KeyId, load_public_key
from bridge.zenoh.session import ZenohSettings
from control.dwa import DwaSettings
from control.mpc.settings import MpcSettings
from control.policies.interface import POLICY_NAMES
from perception.weight_files import default_weights
from vehicle.params import PRESETS, VehicleParams

DEFAULT_ZENOH_PORT = 7447  # Zenoh's usual port, on loopback only
DEFAULT_VEHICLE_KEY = "sim"  # the `<vehicle>` chunk of the Zenoh keys


class ConfigError(ValueError):
    """The configuration is invalid; the message names every bad key."""


class RatesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    control_hz: float = Field(default=50.0, gt=0, le=500, description="MPC rate, Hz")
    control_on_vision: bool = Field(
        default=True, description="a new vision output pulls the next control step forward (lower latency)"
    )
    status_hz: float = Field(default=1.0, gt=0, le=50, description="status publication rate, Hz")
    camera_hz: float = Field(default=20.0, gt=0, le=200, description="expected camera rate, Hz (health check)")
    odometry_hz: float = Field(default=100.0, gt=0, le=1000, description="expected odometry rate, Hz (health check)")


class HealthConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    stale_periods: float = Field(default=10.0, gt=1, description="an input is stale after this many periods")
    camera_stale_frames: float = Field(default=5.0, gt=1, description="the camera is stale after this many frames")
    route_stale_s: float | None = Field(
        default=5.0, gt=0, description="the route is stale after this long, s (None: an on-change route, never stale)"
    )
    vision_stale_s: float = Field(
        default=0.5,
        gt=0,
        description="the vision output is stale this long after the last frame perceived, s (frames that fail "
        "to decode or perceive keep the camera's arrival rate up, not the vision)",
    )
    min_rate_fraction: float = Field(default=0.5, gt=0, le=1, description="freq_ok below this fraction of the rate")
    startup_grace_s: float = Field(default=10.0, ge=0, description="inputs may be absent this long at start-up, s")
    control_timeout_periods: float = Field(
        default=10.0,
        gt=2,
        description="control periods after which a request on CAN is stale (the sender degrades) and a control "
        "step still running is hung (the supervisor degrades); above the MPC's 2-period deadline",
    )
    control_invalid_steps: int = Field(
        default=5, ge=1, description="non-finite or failed control outputs in a row that degrade (the MPC's 5)"
    )
    # a camera frame of the largest accepted size (4096 px a side, `bridge.wire.messages`) as JPEG
    # is a few MB; a raw rgb8 frame of 1920 x 1080 6.2 MB
    max_camera_bytes: int = Field(default=16 << 20, ge=1024, description="larger camera payloads are dropped, bytes")
    max_odometry_bytes: int = Field(default=4096, ge=256, description="larger odometry payloads are dropped, bytes")
    # a route is decoded (pydantic-core, holding the GIL throughout) on a Zenoh thread: 256 KiB is
    # ~2200 waypoints with map data (the simulator's longest route: 274, 31 KB), ~16 ms of decoding
    # on this machine under load; 10000 waypoints held the GIL for 116 ms, starving the CAN sender
    max_route_bytes: int = Field(
        default=256 << 10, ge=1024, description="larger route payloads are dropped, bytes (~2200 waypoints)"
    )
    max_stamp_lead_s: float | None = Field(
        default=2.0,
        gt=0,
        description="camera and odometry stamps further ahead of their stream's own clock are rejected, s "
        "(None: no bound; a replay faster than real time into a daemon needs None)",
    )


class EngageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["manual", "auto"] = Field(
        default="manual",
        description="manual: engage only on an explicit, signed request on lvd/<vehicle>/engage; auto: engage "
        "once at start-up when every input is alive and the ECUs report (the demo). Re-engagement after a "
        "degrade is always explicit.",
    )
    operator_keys: dict[KeyId, str] = Field(
        default_factory=dict,
        description="key id -> an operator's Ed25519 public key: the path of a PEM file (`lvd keygen` writes "
        "one) or the raw 32-byte key in base64. Commands on lvd/<vehicle>/engage must be signed by one of "
        "them; none configured: every remote engage and disengage is refused (docs/security.md)",
    )
    command_max_validity_s: float = Field(
        default=30.0,
        gt=0,
        le=3600,
        description="a signed command that expires later than this from now is refused (s)",
    )
    counter_file: Path | None = Field(
        default=None,
        description="where the highest accepted counter of each operator key is kept across restarts "
        "(replay protection); null: operator-counters.json in log.directory. Unreadable: every remote "
        "command is refused until it is repaired or removed",
    )
    shutdown_stop_s: float = Field(
        default=8.0,
        ge=0,
        description="on SIGTERM/SIGINT while the car moves under control: the minimum-risk stop runs for at "
        "most this long (s) before the daemon disengages and exits (keep it below systemd's TimeoutStopSec, "
        "10 s); 0: disengage at once",
    )

    @field_validator("operator_keys")
    @classmethod
    def _check_keys(cls, keys: dict[str, str]) -> dict[str, str]:
        problems = []
        for key_id, spec in keys.items():
            try:
                load_public_key(spec)
            except ValueError as exc:
                problems.append(f"operator key {key_id!r}: {exc}")
        if problems:
            raise ValueError("; ".join(problems))
        return keys

    def public_keys(self) -> dict[str, Ed25519PublicKey]:
        """The operator keys, loaded (validated at start-up already)."""
        return {key_id: load_public_key(spec) for key_id, spec in self.operator_keys.items()}


class LogConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(default=True, description="write an MCAP log of the drive")
    directory: Path = Field(default=Path("logs"), description="runs go to <directory>/<start>-<run_name>/")
    run_name: str = Field(
        default="drive", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$", description="the run directory's name suffix"
    )
    compression: Literal["zstd", "lz4", "none"] = Field(default="zstd", description="MCAP chunk compression")
    raw_can: bool = Field(default=True, description="log every CAN frame sent and received")
    camera: bool = Field(default=True, description="log the camera frames (the bulk of a log)")
    sync_interval_s: float | None = Field(
        default=1.0,
        gt=0,
        description="s between fdatasyncs of the open log part (what a power loss can lose at most); "
        "null: only when a part ends",
    )
    required: bool = Field(
        default=True,
        description="a failed log writer (a full disk, an I/O error) is a fault: the car stops and engage "
        "is refused until a restart; false: drive on unlogged (the status still says why logging stopped)",
    )
    retain_bytes: int | None = Field(
        default=None,
        ge=0,
        description="the runs in the log directory are kept to this total: the oldest deleted first, the "
        "running one never (checked at start and every retention_check_s); null: nothing is deleted",
    )
    retention_check_s: float = Field(default=60.0, gt=0, description="s between retention passes")


class LiveViewConfig(BaseModel):
    """The live view (`lvd run --foxglove`): the log's channels over Foxglove's WebSocket protocol."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(default=False, description="serve the logged channels live to Foxglove (ws://endpoint)")
    endpoint: str = Field(default=LIVE_VIEW_ENDPOINT, description="HOST:PORT to serve on (port 0: any free one)")
    allow_non_loopback: bool = Field(
        default=False, description="allow a host other than loopback; deployments must opt in explicitly"
    )
    nice: int = Field(
        default=LIVE_VIEW_NICE,
        ge=0,
        le=19,
        description="niceness added to the view's own process: higher, it yields more CPU to the control path",
    )
    idle: bool = Field(
        default=True,
        description="run the view's process in Linux's SCHED_IDLE class: it gets only the CPU time the control "
        "path leaves and never delays a waking control thread (false: the niceness alone)",
    )

    @model_validator(mode="after")
    def _check_endpoint(self) -> LiveViewConfig:
        parse_endpoint(self.endpoint, allow_non_loopback=self.allow_non_loopback)  # ValueError: a clear one
        return self


class PolicyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    lvd_weights: Path = Field(
        default_factory=lambda: default_weights("lvd"),
        description="LVD network weights (default: $LVD_MODELS_DIR/lvd.pt, else the shipped file)",
    )
    pilotnet_weights: Path = Field(
        default_factory=lambda: default_weights("pilotnet"),
        description="PilotNet weights (default: $LVD_MODELS_DIR/pilotnet.pt, else the shipped file)",
    )
    lvd_weights_sha256: str | None = Field(default=None, description="expected sha256 of the LVD weights")
    pilotnet_weights_sha256: str | None = Field(default=None, description="expected sha256 of the PilotNet weights")
    torch_threads: int = Field(default=1, ge=1, le=64, description="intra-op threads of the network")
    int8_inference: bool = Field(
        default=True,
        description="the LVD network's large layers in int8 on x86 CPUs (about 2 ms less per frame; "
        "outputs within 1e-3 of float32); false: float32 throughout",
    )
    jpeg_dct_decode: bool = Field(
        default=True,
        description="decode LVD-NMPC's JPEG frames at the network's input scale in the DCT domain "
        "(0.6 ms less per frame; c and w within 1e-5 1/m and 1e-4 of a full-size decode); false: full size",
    )
    lvd_detector_check: bool = Field(
        default=True,
        description="LVD-NMPC checks its network against the camera obstacle detector: each candidate "
        "offset's free distance the shorter of the two, the candidates that run into a standing track "
        "charged a hit (control.policies.detector_check; the detector runs on a thread of its own a "
        "frame behind the network: ~4-6 ms of CPU a frame, off the frame's latency); false: the network alone",
    )
    perception_nice: int | None = Field(
        default=-10,
        ge=-20,
        le=19,
        description="niceness of the perception child where the process may lower it (root or CAP_SYS_NICE): "
        "on the latency's critical path, it then wins a core from the logger and other work; None: inherit",
    )
    perception_process: bool = Field(
        default=True, description="run perception in a child process (no GIL contention with the loop and CAN)"
    )


class DaemonSettings(BaseSettings):
    """Everything `lvd run` needs."""

    model_config = SettingsConfigDict(
        env_prefix="LVD_", env_nested_delimiter="__", extra="forbid", frozen=True, validate_default=True
    )

    vehicle: str = Field(default=DEFAULT_VEHICLE_KEY, pattern=r"^[A-Za-z0-9_.-]+$", description="Zenoh key chunk")
    vehicle_preset: Literal["model-car", "passenger-car"] = Field(
        default="passenger-car", description=f"vehicle parameters: one of {sorted(PRESETS)}"
    )
    policy: Literal["lvd-nmpc", "dwa-nmpc", "pilotnet"] = Field(
        default="lvd-nmpc", description="driving policy: lvd-nmpc, dwa-nmpc or pilotnet"
    )
    zenoh: ZenohSettings = Field(
        default_factory=lambda: ZenohSettings(listen=[f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}"]),
        description="how the daemon joins Zenoh (by default it listens on loopback)",
    )
    can: CanSettings = Field(
        default_factory=lambda: CanSettings(interface="virtual", channel="lvd-sim"),
        description="the CAN bus to the ECUs (python-can; the default: its in-process virtual bus)",
    )
    rates: RatesConfig = Field(default=RatesConfig(), description="the control, status and expected input rates")
    health: HealthConfig = Field(default=HealthConfig(), description="when inputs are stale and what is dropped")
    engage: EngageConfig = Field(default=EngageConfig(), description="engaging, operator keys and the stop on exit")
    # deadline: two control periods; a solve slower than that (a starved CPU) falls back to the
    # shifted previous plan, and five in a row start the minimum-risk stop
    mpc: MpcSettings = Field(
        default_factory=lambda: MpcSettings(control_period=0.02, deadline_s=0.04),
        description="the MPC (OSQP) that tracks the planned path",
    )
    dwa: DwaSettings = Field(default=DwaSettings(), description="the DWA planner of the dwa-nmpc policy")
    models: PolicyConfig = Field(default=PolicyConfig(), description="the networks' weights and the perception")
    log: LogConfig = Field(default=LogConfig(), description="the MCAP log of every drive")
    foxglove: LiveViewConfig = Field(default=LiveViewConfig(), description="the live view (lvd run --foxglove)")

    @model_validator(mode="after")
    def _check_policy(self) -> DaemonSettings:
        assert self.policy in POLICY_NAMES
        if self.foxglove.enabled and not self.log.enabled:
            raise ValueError("foxglove: the live view serves what the log writes; it needs log.enabled")
        return self

    @property
    def counter_file(self) -> Path:
        """The operator commands' counter file (`engage.counter_file`, by default in the log directory)."""
        return self.engage.counter_file or self.log.directory / "operator-counters.json"

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # init kwargs carry file + CLI (merged by `load_settings`); the environment sits between them
        return (init_settings, env_settings)


def read_config_file(path: Path) -> dict[str, Any]:
    """A TOML (.toml) or JSON (.json) config file as a dict; ConfigError naming the file otherwise."""
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"config file {path}: {exc.strerror or exc}") from exc
    is_json = path.suffix.lower() == ".json"
    try:
        data = json.loads(text) if is_json else tomllib.loads(text.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path}: not valid {'JSON' if is_json else 'TOML'}: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: the top level must be a table/object")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], value); the value is read as JSON when it parses, else a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r}: expected key=value, e.g. can.channel=vcan0")
    try:
        value: Any = json.loads(raw)
    except ValueError:
        value = raw
    return [part for part in key.strip().split(".") if part], value


def _set_path(tree: dict[str, Any], path: Sequence[str], value: Any) -> None:
    node = tree
    for part in path[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[path[-1]] = value


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _format_errors(exc: ValidationError, source: str) -> str:
    lines = [f"invalid configuration ({source}):"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "<root>"
        got = err.get("input")
        shown = repr(got) if not isinstance(got, dict) else "{...}"
        if len(shown) > 80:
            shown = shown[:77] + "..."
        lines.append(f"  {key}: {err['msg']} (got {shown})")
    return "\n".join(lines)


def load_settings(
    config_file: Path | None = None,
    overrides: Sequence[str] = (),
    cli: Mapping[str, Any] | None = None,
) -> DaemonSettings:
    """File, then environment, then CLI (`overrides` as key=value strings, `cli` as dotted keys)."""
    data: dict[str, Any] = read_config_file(config_file) if config_file is not None else {}
    top: dict[str, Any] = {}
    for text in overrides:
        path, value = parse_override(text)
        _set_path(top, path, value)
    for dotted, value in (cli or {}).items():
        if value is not None:
            _set_path(top, dotted.split("."), value)
    # the environment must beat the file but lose to the CLI: read it via a settings pass of its own
    env_only = _environment_values()
    merged = _merge(_merge(_merge(_defaults(), data), env_only), top)
    source = f"{config_file or 'defaults'} + environment + command line"
    try:
        return DaemonSettings(**merged)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc, source)) from None


def _defaults() -> dict[str, Any]:
    """The defaults as nested data, so that a partial section (`can.channel=vcan0`) overrides only
    its key and keeps the rest of the section's defaults (pydantic would replace the whole model)."""
    out: dict[str, Any] = {}
    for name, info in DaemonSettings.model_fields.items():
        value = info.get_default(call_default_factory=True)
        out[name] = json.loads(value.model_dump_json()) if isinstance(value, BaseModel) else value
    return out


def _environment_values() -> dict[str, Any]:
    """The LVD_* environment as a nested dict (pydantic-settings' own parsing of it)."""
    from pydantic_settings import EnvSettingsSource

    source = EnvSettingsSource(DaemonSettings)
    values: dict[str, Any] = source()
    return values


def perception_spec(settings: DaemonSettings, params: VehicleParams) -> PerceptionSpec | None:
    """The child-process perception of these settings (None when it is configured off)."""
    if not settings.models.perception_process:
        return None
    m = settings.models
    return PerceptionSpec(
        settings.policy,
        params,
        m.lvd_weights,
        m.pilotnet_weights,
        m.lvd_weights_sha256,
        m.pilotnet_weights_sha256,
        m.torch_threads,
        nice=m.perception_nice,
        int8=m.int8_inference,
        dct_decode=m.jpeg_dct_decode,
        detector_check=m.lvd_detector_check,
    )


def settings_json(settings: DaemonSettings) -> dict[str, Any]:
    """The configuration as JSON-able data (what goes into the log's metadata)."""
    data: dict[str, Any] = json.loads(settings.model_dump_json())
    return data
