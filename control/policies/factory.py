"""Build a driving policy by name, with its networks loaded from the shipped weight files.

The daemon, the simulator evaluation and the offline re-run all build their policy here, so they
drive the same code with the same weights (checked against their sha256 at load).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from control.dwa import DwaSettings
from control.mpc.settings import MpcSettings
from control.policies.detector_check import DetectorCheck
from control.policies.dwa_nmpc import CircleDetector, DwaNmpcPolicy
from control.policies.interface import POLICY_NAMES, DrivingPolicy, FloatArray, Image
from control.policies.lvd_nmpc import LvdNmpcPolicy
from control.policies.pilotnet import PilotNetPolicy
from perception.candidates import candidate_settings
from perception.weight_files import default_weights
from vehicle.params import VehicleParams

# the shipped weights, or those of $LVD_MODELS_DIR (perception.weight_files), as at import
DEFAULT_LVD_WEIGHTS = default_weights("lvd")
DEFAULT_PILOTNET_WEIGHTS = default_weights("pilotnet")


class PolicyError(ValueError):
    """An unknown policy, or its weights cannot be loaded; the message says which and why."""


@dataclass(frozen=True)
class BuiltPolicy:
    policy: DrivingPolicy
    weights_hash: str | None  # sha256 of the weight file it loaded (None: no network)


def build_policy(
    name: str,
    params: VehicleParams,
    *,
    mpc_settings: MpcSettings | None = None,
    dwa_settings: DwaSettings | None = None,
    lvd_weights: Path = DEFAULT_LVD_WEIGHTS,
    pilotnet_weights: Path = DEFAULT_PILOTNET_WEIGHTS,
    lvd_sha256: str | None = None,
    pilotnet_sha256: str | None = None,
    torch_threads: int = 1,
    int8: bool = True,
    dct_decode: bool = True,
    lvd_detector: bool = False,
) -> BuiltPolicy:
    """The policy `name` (one of POLICY_NAMES) for vehicle `params`. `int8`: the LVD network's large
    layers in int8 where the CPU supports it (perception.int8_linear; float32 elsewhere).
    `dct_decode`: LVD-NMPC's JPEG frames decoded at the network's scale (LvdNmpcPolicy.input_size).
    `lvd_detector`: LVD-NMPC checks its free-distance head against the camera obstacle detector
    (`control.policies.detector_check`; weights with the head only)."""
    if name not in POLICY_NAMES:
        raise PolicyError(f"unknown policy {name!r}: choose one of {', '.join(POLICY_NAMES)}")
    if name == "lvd-nmpc":
        from perception.inference import LvdPerception
        from perception.int8_linear import available, quantize_for_inference
        from perception.weights import WeightsError, file_sha256, load_lvd

        try:
            net, meta = load_lvd(lvd_weights, lvd_sha256)
        except (WeightsError, OSError) as exc:
            raise PolicyError(f"lvd-nmpc: {exc}") from exc
        if int8 and available():
            net = quantize_for_inference(net)
        try:
            cands = candidate_settings(meta.get("route_candidates"))
        except (TypeError, ValueError) as exc:
            raise PolicyError(f"lvd-nmpc: {lvd_weights}: bad route_candidates metadata: {exc}") from exc
        perception = LvdPerception(net, net.config, params, num_threads=torch_threads, candidates=cands)
        camera_hz = meta.get("camera_hz")  # the frame rate the network's memory was trained on
        period = 1.0 / float(camera_hz) if camera_hz else None
        # the foveated input needs the full-size frame; the uniform one is decoded at its DCT scale
        size = (net.config.image_width, net.config.image_height) if dct_decode and net.config.fovea is None else None
        check = None
        if lvd_detector:
            if net.free_head is None or cands is None:
                raise PolicyError(f"lvd-nmpc: {lvd_weights} has no free-distance head for the detector to check")
            check = DetectorCheck(params, circle_detector(params), net.config.free_range)
            size = None  # the detector's thresholds are tuned on full-size frames
        policy = LvdNmpcPolicy(
            params, perception, mpc_settings, frame_period=period, input_size=size, candidates=cands, check=check
        )
        return BuiltPolicy(policy, file_sha256(lvd_weights))
    if name == "pilotnet":
        from perception.inference import PilotNetPerception
        from perception.weights import WeightsError, file_sha256, load_pilotnet

        try:
            pilot, _ = load_pilotnet(pilotnet_weights, pilotnet_sha256)
        except (WeightsError, OSError) as exc:
            raise PolicyError(f"pilotnet: {exc}") from exc
        return BuiltPolicy(
            PilotNetPolicy(params, PilotNetPerception(pilot, num_threads=torch_threads)), file_sha256(pilotnet_weights)
        )
    return BuiltPolicy(DwaNmpcPolicy(params, circle_detector(params), mpc_settings, dwa_settings), None)


def circle_detector(params: VehicleParams) -> CircleDetector:
    """The camera obstacle detector of `params`' camera as circles in the map frame (DWA-NMPC's
    perception, LVD-NMPC's detector check)."""
    from perception.obstacle_detector import ObstacleDetector, to_obstacles
    from vehicle.camera import CameraGeometry

    detector = ObstacleDetector(CameraGeometry.for_vehicle(params))

    def detect(image: Image, pose: tuple[float, float, float]) -> FloatArray:
        return to_obstacles(detector.detect(image), pose)

    return detect
