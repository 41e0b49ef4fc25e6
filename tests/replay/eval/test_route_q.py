"""The route candidates' Q-learning experience: the deployed controller drives a training world in
the evaluation's fast trial, exploring when told to; every frame the network saw is a transition
with its latent and the candidate driven; `lvd train route-q` trains only the Q layers on it."""

from __future__ import annotations

import random
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from bridge.cli.main import main
from control.policies.factory import build_policy
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.candidates import CandidateSettings, candidate_grid, candidate_settings
from perception.lvd_net import LvdNet
from perception.train.route_q import load_experience
from perception.weights import load_lvd, save_model
from replay.eval.route_q import CollectSettings, ExploringPolicy, clearance, collect_experience
from tests.perception.train.tiny import tiny_config
from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import road
from vehicle.sim.world import EVAL_SEED_START, Box, StaticObstacle, World

SEED = 700_000  # a training world
K = candidate_grid(CandidateSettings())[0].size


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "lvd.pt"
    meta = {"camera_hz": 10.0, "route_candidates": asdict(CandidateSettings()), "stage": "tiny"}
    save_model(LvdNet(tiny_config()), path, config=tiny_config(), metadata=meta, int8=True)  # as shipped
    return path


def _collect(weights: Path, out: Path, epsilon: float) -> dict[str, object]:
    settings = CollectSettings(episodes=1, seed=SEED, epsilon=epsilon, epsilon_near=epsilon, max_time=2.0)
    return collect_experience(weights, out, ["straight"], settings, report=lambda _: None)


def test_every_frame_the_network_saw_is_a_transition_and_exploring_changes_what_is_driven(
    weights: Path, tmp_path: Path
) -> None:
    meta = _collect(weights, tmp_path / "greedy", 0.0)
    assert meta["explored"] == 0 and meta["outcomes"] == {"TIMEOUT": 1}
    (greedy,) = load_experience([tmp_path / "greedy"])
    assert 15 <= greedy.action.size <= 21  # 10 Hz for 2 s (the first frames wait for the first control step)
    assert greedy.latent.shape == (greedy.action.size, tiny_config().reduced) and np.all(np.isfinite(greedy.latent))
    assert np.all((greedy.action >= 0) & (greedy.action < K))
    reward, done = greedy.rewards(0.98)
    assert not done.any() and np.all(np.isfinite(reward))  # a timeout is cut off, not ended
    assert greedy.progress[:-1].sum() > 0.0 and np.all(greedy.deviation >= 0.0)  # the car moved on along the route

    explored = _collect(weights, tmp_path / "explore", 1.0)
    (other,) = load_experience([tmp_path / "explore"])
    assert explored["explored"] == other.action.size  # every segment forced a candidate
    n = min(other.action.size, greedy.action.size)
    assert np.any(other.action[:n] != greedy.action[:n])  # and the forced one was driven

    shard = next((tmp_path / "explore").glob("route-q-*.npz"))
    stamp = shard.stat().st_mtime_ns
    again = _collect(weights, tmp_path / "explore", 1.0)  # resumed: nothing driven again
    assert again["transitions"] == explored["transitions"] and shard.stat().st_mtime_ns == stamp


def test_clearance_is_the_gap_between_the_footprint_and_the_nearest_box() -> None:
    world = World(road("straight"), PASSENGER_CAR, EVAL_SEED_START)
    x, y, heading = world.road.pose_at(50.0)
    bx, by, _ = world.road.pose_at(50.0, 3.0)  # a 1 m box 3 m to the left of the centreline
    world.static.append(StaticObstacle(Box(bx, by, heading, 1.0, 1.0, 1.0), 50.0, 3.0, False))
    half = 0.5 * PASSENGER_CAR.width
    assert clearance(world, x, y, heading, 0.0) == pytest.approx(3.0 - 0.5 - half, abs=1e-6)
    lx, ly, _ = world.road.pose_at(50.0, 2.5)
    assert clearance(world, lx, ly, heading, 0.0) == 0.0  # overlapping
    fx, fy, _ = world.road.pose_at(5.0)
    assert clearance(world, fx, fy, heading, 0.0) == float("inf")  # nothing near


def test_train_route_q_trains_the_q_layers_only(weights: Path, tmp_path: Path) -> None:
    out = tmp_path / "q.pt"
    argv = ["train", "route-q", "--weights", str(weights), "-o", str(out), "--work", str(tmp_path / "work")]
    argv += ["--episodes", "1", "--max-time", "2.0", "--epsilon", "1", "--iterations", "1", "--steps", "20"]
    assert main(argv) == 0
    before, _ = load_lvd(weights)
    after, meta = load_lvd(out)
    assert meta["stage"] == "tiny+route-q" and meta["route_q"]["episodes"] == 1
    assert candidate_settings(meta["route_candidates"]) == CandidateSettings()  # as the file it started from
    b, a = before.state_dict(), after.state_dict()
    assert not torch.equal(a["q_latent.weight"], b["q_latent.weight"])
    assert all(torch.equal(a[k], b[k]) for k in b if not k.startswith("q_"))


def test_train_route_q_refuses_curvature_weights(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "curvature.pt"
    save_model(LvdNet(tiny_config()), path, config=tiny_config(), metadata={"camera_hz": 10.0})
    argv = ["train", "route-q", "--weights", str(path), "-o", str(tmp_path / "q.pt"), "--work", str(tmp_path / "w")]
    assert main(argv) == 2
    assert "route-candidate weights" in capsys.readouterr().err and not (tmp_path / "q.pt").exists()


def test_exploring_needs_weights_that_drive_the_route_candidates(tmp_path: Path) -> None:
    path = tmp_path / "curvature.pt"
    save_model(LvdNet(tiny_config()), path, config=tiny_config(), metadata={"camera_hz": 10.0})
    learner = build_policy("lvd-nmpc", PASSENGER_CAR, lvd_weights=path).policy
    assert isinstance(learner, LvdNmpcPolicy) and learner.candidates is None
    with pytest.raises(ValueError, match="route candidates"):
        ExploringPolicy(learner, CollectSettings(), random.Random(0))
