"""The driving policy of a daemon configuration: `build_from_settings` is the one place that maps
`DaemonSettings` (policy name, MPC and DWA settings, the `models` section) onto
`control.policies.factory.build_policy`, so that `lvd run`, the demo, the latency bench, the
offline re-run and the closed-loop evaluation build the same policy from the same settings;
`build_daemon` adds the perception child those settings ask for and the `Daemon` around them.

The perception child (`bridge.daemon.perception_process`) builds its copy from a picklable
`PerceptionSpec` instead (`bridge.daemon.config.perception_spec` fills it from these settings).
"""

from __future__ import annotations

from bridge.daemon.config import DaemonSettings, perception_spec
from bridge.daemon.daemon import Daemon
from bridge.daemon.perception_process import PerceptionProcess
from control.policies.factory import BuiltPolicy, build_policy
from vehicle.params import VehicleParams


def build_from_settings(settings: DaemonSettings, params: VehicleParams) -> BuiltPolicy:
    """`settings.policy` for vehicle `params`, its networks from `settings.models` (weight files,
    expected sha256, torch threads, int8 layers, DCT-domain JPEG decoding); PolicyError if unknown
    or its weights do not load."""
    m = settings.models
    return build_policy(
        settings.policy,
        params,
        mpc_settings=settings.mpc,
        dwa_settings=settings.dwa,
        lvd_weights=m.lvd_weights,
        pilotnet_weights=m.pilotnet_weights,
        lvd_sha256=m.lvd_weights_sha256,
        pilotnet_sha256=m.pilotnet_weights_sha256,
        torch_threads=m.torch_threads,
        int8=m.int8_inference,
        dct_decode=m.jpeg_dct_decode,
        lvd_detector=m.lvd_detector_check,
    )


def build_daemon(settings: DaemonSettings, params: VehicleParams) -> Daemon:
    """The daemon of `settings` (not started): its policy, and its perception stage in a child
    process where `settings` put it there; PolicyError as `build_from_settings`."""
    built = build_from_settings(settings, params)
    spec = perception_spec(settings, params)
    return Daemon(
        settings,
        built.policy,
        params,
        weights_hash=built.weights_hash,
        perception_process=None if spec is None else PerceptionProcess(spec),
    )
