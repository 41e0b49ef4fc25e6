"""DAgger rounds: the deployed controller drives (mixed with the camera-limited expert at the
round's share), the drive's frames are labelled from the simulator's truth, and imitation can train
on the shards beside the teacher's dataset."""

from __future__ import annotations

import random
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNet
from perception.train.dataset import DatasetSettings, LvdDataset, camera_rows
from perception.weights import save_model
from replay.eval.closed_loop import run_trial
from replay.eval.dagger import DaggerSettings, MixedPolicy, collect_round
from tests.perception.train.tiny import tiny_config

SEED = 500_000  # a training world


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "lvd.pt"
    meta = {"camera_hz": 10.0, "route_candidates": asdict(CandidateSettings())}
    save_model(LvdNet(tiny_config()), path, config=tiny_config(), metadata=meta)
    return path


def _round(weights: Path, out: Path, beta: float) -> dict[str, object]:
    settings = DaggerSettings(episodes=1, beta0=beta, max_time=1.5, seed=SEED)
    return collect_round(weights, out, 1, ["straight"], settings, DatasetSettings(), tiny_config(), lambda _: None)


def test_with_the_teacher_driving_throughout_the_drive_is_the_teachers(weights: Path, tmp_path: Path) -> None:
    meta = _round(weights, tmp_path / "d", 1.0)
    assert meta["teacher_share"] == 1.0 and meta["samples"] == 15  # frames at 0, 0.1, .., 1.4 s (last step 1.48 s)
    ep = LvdDataset(tmp_path / "d", tiny_config()).episodes[0]
    assert np.all(np.isnan(ep.c)) and np.all(np.isnan(ep.steer))  # no teacher's drive to label them from
    assert ep.scores is not None and np.all(np.isfinite(ep.scores)) and np.all((ep.w >= 0) & (ep.w <= 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = run_trial("camera-expert", "straight", SEED, max_time=1.5, reference=False)
    rows = camera_rows(alone.t, 10.0)
    np.testing.assert_allclose(ep.states[:, 0], alone.x[rows], atol=1e-4)
    np.testing.assert_allclose(ep.states[:, 3], alone.speed[rows], atol=1e-4)


def test_with_the_learner_driving_the_teacher_never_does(weights: Path, tmp_path: Path) -> None:
    meta = _round(weights, tmp_path / "d", 0.0)
    assert meta["teacher_share"] == 0.0
    again = _round(weights, tmp_path / "d", 0.0)  # resumed: the shard is kept
    assert again["samples"] == meta["samples"] and again["shards"] == meta["shards"]


def test_the_schedule_moves_towards_the_learner() -> None:
    s = DaggerSettings(beta0=0.5)
    assert [s.beta(r) for r in (1, 2, 3)] == [0.5, 0.25, 0.125]


def test_who_drives_is_drawn_per_segment(weights: Path) -> None:
    from control.policies.factory import build_policy
    from control.policies.interface import VehicleState
    from replay.eval.reference_drivers import CameraExpertPolicy
    from replay.eval.trial_setup import route_view
    from vehicle.sim.routes import params_for, road
    from vehicle.sim.world import make_world

    params = params_for("straight")
    world = make_world(road("straight"), params, SEED)
    learner = build_policy("lvd-nmpc", params, lvd_weights=weights).policy
    mixed = MixedPolicy(learner, CameraExpertPolicy(world), 0.5, 2.0, random.Random(1))
    view = route_view(world.road, params)
    x0, y0, h0 = world.road.start_pose()
    drivers = []
    for k in range(300):  # 6 s at 50 Hz: three segments
        state = VehicleState(0.02 * k, x0, y0, h0, 0.0)
        mixed.control(state, view, None)
        drivers.append(mixed.teacher_drives)
    assert all(len(set(drivers[i : i + 100])) == 1 for i in (0, 100, 200))  # fixed within a segment
    assert mixed.steps == 300 and mixed.teacher_steps == 100 * sum(drivers[i] for i in (0, 100, 200))


def test_lvd_eval_dagger_names_bad_input(tmp_path: Path) -> None:
    from replay.eval.cli import main

    assert main(["eval", "dagger", "--out", str(tmp_path / "d"), "--round", "0"]) == 2
    assert main(["eval", "dagger", "--out", str(tmp_path / "d"), "--lvd-weights", str(tmp_path / "none.pt")]) == 2
    assert not (tmp_path / "d").exists()  # nothing written for a refused round
