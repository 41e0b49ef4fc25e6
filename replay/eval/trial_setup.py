"""What a closed-loop trial is made of (`replay.eval.closed_loop` runs them): the evaluation
routes and seeds, the policy as the daemon builds it, the route as the daemon receives it, the
expert's reference drive and the per-control-step record a trial fills.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from control.mpc.settings import MpcSettings
from control.policies.factory import DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS
from control.policies.interface import ControlOutput, DrivingPolicy, PerceptionOutput, RouteView, VehicleState
from perception.geometry import desired_path, to_world
from vehicle.params import VehicleParams
from vehicle.sim.expert import default_max_time, run_episode
from vehicle.sim.metrics import CRASH_OUTCOMES
from vehicle.sim.routes import ROUTES, Road
from vehicle.sim.trial_record import Trajectory, TrialRecord
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START, Outcome, SeedSet, World, seed_split

FloatArray = NDArray[np.float64]

# The evaluation set (`--routes all`): the ten passenger-car routes of the paper's Experiment I
# analogue — a straight, a sinusoid, a full circle, quarter turns of R 30 m both ways, R 100 m
# left and R 300 m right, the S-bend, the rural road and the narrowing road. Left out: the mirror
# twins arc-right-r100 / arc-left-r300 (the other directions of radii already in the set) and the
# two model-car routes (another vehicle and speed scale; Experiment II, see `lvd eval` plots).
EVAL_ROUTES: tuple[str, ...] = (
    "straight",
    "sinusoid",
    "circle",
    "arc-left-r30",
    "arc-right-r30",
    "arc-left-r100",
    "arc-right-r300",
    "s-bend",
    "rural-road",
    "narrowing",
)
CAMERA_HZ = 20.0  # Hz, the daemon's expected camera rate (`rates.camera_hz`) and the demo's
CONTROL_PERIOD = 0.02  # s, the daemon's 50 Hz control rate
PERCEPTION_FAILURES = 5  # consecutive perception errors before the minimum-risk stop (the daemon's)
DESIRED_DT = 0.1  # s between the points of a desired trajectory (the MPC's prediction step)

# sees every perception output of a fast trial (the plots): policy, time s, state, output
FrameHook = Callable[[DrivingPolicy, float, VehicleState, PerceptionOutput], None]


class EvaluationError(ValueError):
    """Bad evaluation input: an unknown route or policy, a training seed, no trials."""


def crashed(record: TrialRecord) -> bool:
    return record.outcome in CRASH_OUTCOMES


def info(record: TrialRecord, key: str, default: float = 0.0) -> float:
    """A number the runner left in `record.extra` (distance, route_length, duration, wall_s)."""
    value = record.extra.get(key, default)
    return float(value) if isinstance(value, int | float) else default


def trial_seeds(seed: int, trials: int) -> list[int]:
    """The seeds of trials 0 .. trials - 1 from the base seed (the same for every route and policy):
    all evaluation seeds (Table I) or all validation seeds (for choosing among variants). A training
    seed is refused (the networks were trained on those worlds), and so is a run that would cross
    from the validation seeds into the evaluation seeds."""
    if trials < 1:
        raise EvaluationError("trials must be at least 1")
    if seed < 0 or seed_split(seed) is SeedSet.TRAINING:
        raise EvaluationError(
            f"seed {seed} is a training seed: evaluation seeds start at {EVAL_SEED_START:,}, validation "
            f"seeds at {VALIDATION_SEED_START:,} (the networks were trained on the worlds below it)"
        )
    if seed_split(seed + trials - 1) is not seed_split(seed):
        raise EvaluationError(
            f"seeds {seed:,} .. {seed + trials - 1:,} run from the validation into the evaluation seeds "
            f"({EVAL_SEED_START:,} ..): one set a run"
        )
    return list(range(seed, seed + trials))


def resolve_routes(spec: str | Sequence[str]) -> list[str]:
    """`all` -> EVAL_ROUTES; else the comma-separated (or listed) names, each checked."""
    names = list(EVAL_ROUTES) if spec == "all" else (spec.split(",") if isinstance(spec, str) else list(spec))
    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise EvaluationError("no routes given")
    for name in names:
        if name not in ROUTES:
            raise EvaluationError(f"unknown route {name!r}; choose from all, {', '.join(ROUTES)}")
    return names


def fast_mpc_settings() -> MpcSettings:
    """The daemon's MPC settings (`DaemonSettings.mpc`) with the deadline off (see `closed_loop`)."""
    from bridge.daemon.config import DaemonSettings

    return DaemonSettings().mpc.model_copy(update={"deadline_s": None})


def make_policy(
    name: str,
    params: VehicleParams,
    *,
    lvd_weights: Path = DEFAULT_LVD_WEIGHTS,
    pilotnet_weights: Path = DEFAULT_PILOTNET_WEIGHTS,
    torch_threads: int = 1,
    lvd_detector: bool | None = None,
) -> DrivingPolicy:
    """The policy as the daemon builds it from its default settings (`build_from_settings`), with
    these weight files and intra-op threads, the MPC deadline off and `lvd_detector` as
    `models.lvd_detector_check` (None: the daemon's default)."""
    from bridge.daemon.config import DaemonSettings
    from bridge.daemon.policy_setup import build_from_settings

    base = DaemonSettings()
    files: dict[str, object] = {
        "lvd_weights": lvd_weights,
        "pilotnet_weights": pilotnet_weights,
        "torch_threads": torch_threads,
    }
    if lvd_detector is not None:
        files["lvd_detector_check"] = lvd_detector
    settings = base.model_copy(
        update={"policy": name, "models": base.models.model_copy(update=files), "mpc": fast_mpc_settings()}
    )
    return build_from_settings(settings, params).policy


def route_view(rd: Road, params: VehicleParams) -> RouteView:
    """The route as the daemon receives it: the simulated vehicle's route message (its waypoints,
    the road's width and speed limit), converted as the daemon converts it."""
    from bridge.daemon.route_view import route_view as message_view
    from bridge.sim.vehicle import route_message

    return message_view(route_message(rd, params, 0.0, 0))


def implied_desired(out: ControlOutput, state: VehicleState, params: VehicleParams, n: int = 30) -> FloatArray:
    """The step's desired trajectory; for PilotNet (none of its own) the arc its steering implies,
    at its commanded speed, over the same 3 s horizon."""
    if len(out.desired):
        return np.asarray(out.desired, dtype=float)
    if not (math.isfinite(out.c) and math.isfinite(out.w)):
        return np.zeros((0, 3))
    return to_world(desired_path(out.c, out.w, params.max_speed, horizon=3.0, n=n), state.pose)


def warn_seed(seed: int) -> None:
    """A warning (at the caller of the caller: `run_trial`'s) for a training seed."""
    if seed_split(seed) is SeedSet.TRAINING:
        warnings.warn(
            f"seed {seed} is a training seed (< {VALIDATION_SEED_START:,}): not a held-out world", stacklevel=3
        )


def expert_reference(world: World) -> Trajectory:
    """The ground truth of e_xy and e_c: the expert (the paper's human driver) through the same world."""
    ep = run_episode(world)
    return Trajectory(ep.t, ep.x, ep.y, ep.heading, ep.speed)


@dataclass
class Steps:
    """Per control step: time, true pose, actuated speed and steering, plan, processing time."""

    rows: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    c: list[float] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)
    desired: list[FloatArray | None] = field(default_factory=list)

    def record(self, policy: str, route: str, seed: int, outcome: Outcome, extra: dict[str, object]) -> TrialRecord:
        arr = np.array(self.rows, dtype=float).reshape(-1, 6)
        return TrialRecord(
            method=policy,
            route=route,
            seed=seed,
            outcome=outcome,
            t=arr[:, 0],
            x=arr[:, 1],
            y=arr[:, 2],
            heading=arr[:, 3],
            speed=arr[:, 4],
            steer=arr[:, 5],
            c_pred=np.array(self.c, dtype=float),
            step_ms=np.array(self.ms, dtype=float),
            desired=self.desired,
            desired_dt=DESIRED_DT,
            extra=extra,
        )


__all__ = [
    "CAMERA_HZ",
    "DESIRED_DT",
    "EVAL_ROUTES",
    "EvaluationError",
    "FrameHook",
    "Steps",
    "crashed",
    "default_max_time",
    "expert_reference",
    "fast_mpc_settings",
    "implied_desired",
    "info",
    "make_policy",
    "resolve_routes",
    "route_view",
    "trial_seeds",
    "warn_seed",
]


@dataclass(frozen=True)
class TrialJob:
    """One trial to run: a method on a route's world of a seed (what a worker needs, picklable)."""

    policy: str
    route: str
    seed: int
    fast: bool = True
    max_time: float | None = None
    lvd_weights: Path = DEFAULT_LVD_WEIGHTS
    pilotnet_weights: Path = DEFAULT_PILOTNET_WEIGHTS
    overrides: tuple[str, ...] = ()  # daemon configuration (transport mode)
    choice_audit: bool = False  # LVD-NMPC's candidates judged on the truth each frame (`replay.eval.choice_audit`)
    lvd_detector: bool | None = None  # `models.lvd_detector_check` (None: the daemon's default)
