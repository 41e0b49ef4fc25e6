"""The training dataset: generated from the simulator's expert, frames as the live path sees them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.candidates import CandidateSettings
from perception.frames import preprocess
from perception.lvd_net import LvdNetConfig
from perception.memory import AugmentedMemory
from perception.train.dataset import (
    DatasetSettings,
    LvdDataset,
    episode_plan,
    render_episode,
    resize_frame,
    to_input,
    vehicle_routes,
    window_indices,
)
from tests.perception.train.tiny import make_tiny_dataset, tiny_config
from vehicle.params import PASSENGER_CAR
from vehicle.sim.render import make_camera
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import make_world


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("ds"))


def test_shards_hold_frames_labels_and_inputs(tiny: Path) -> None:
    cfg = tiny_config()
    data = LvdDataset(tiny, cfg)
    assert len(data.episodes) == 3
    assert [(e.route, e.seed) for e in data.episodes] == [("arc-left-r30", 0), ("straight", 1), ("arc-left-r30", 2)]
    ep = data.episodes[0]
    n = len(ep)
    assert n == 25  # frames at t = 0, 0.1, .., 2.4 s (the expert stops before 2.5 s)
    assert ep.frames.shape == (n, cfg.image_height, cfg.image_width, 3) and ep.frames.dtype == np.uint8
    assert ep.pilot.shape == (n, 3, 66, 200) and ep.pilot.dtype == np.uint8
    assert ep.reference.shape == (n, cfg.ref_points, 2)
    assert np.all((ep.w >= 0) & (ep.w <= 1))  # the traversable width
    with np.load(tiny / data.meta["shards"][0]) as z:
        assert z["w_speed"][-1] > z["w_speed"][0]  # the earlier label: the expert accelerates from standstill
        assert np.all(z["allowed"] > 0) and np.all(z["allowed"] <= 30.0)
    assert np.all(np.isfinite(ep.c))
    # The reference window: 90 m ahead (3 s at top speed) along +x on the straight route, bending
    # left (+y) into the arc ahead on arc-left-r30.
    straight = data.episodes[1].reference[0]
    assert straight[-1, 0] == pytest.approx(90.0, abs=1.0) and abs(straight[-1, 1]) < 0.5
    assert ep.reference[0, -1, 1] > 3.0
    # the teacher's scores of the route-relative candidates, one row per frame
    k = CandidateSettings().count
    assert ep.scores is not None and ep.scores.shape == (n, k) and np.all(np.isfinite(ep.scores))
    assert data.meta["candidates"]["offsets"] == list(CandidateSettings().offsets)
    first, cfg_c = data.episodes[1].scores, CandidateSettings()
    centre_full = cfg_c.offsets.index(0.0) * len(cfg_c.levels)  # offset-major, level 1 first
    assert first is not None and int(np.argmax(first[0])) == centre_full  # the empty straight's start


@pytest.mark.parametrize("foveated", [False, True])
def test_stored_frames_are_what_the_live_preprocess_gives(foveated: bool) -> None:
    from perception.frames import decode_jpeg, encode_jpeg
    from perception.train.dataset import as_sent

    params = params_for("arc-left-r30")
    world = make_world(road("arc-left-r30"), params, 3)
    fovea = LvdNetConfig.for_vehicle(params).fovea if foveated else None
    rgb = make_camera(params, 3).render_world(world, (0.0, 0.0, 0.0), 0.0, 0)
    live = preprocess(decode_jpeg(encode_jpeg(rgb)), fovea=fovea)  # the daemon's frame: the camera's JPEG
    stored = to_input(resize_frame(as_sent(rgb), fovea)[None])[0].numpy()
    np.testing.assert_allclose(stored, live, atol=1e-6)


def test_windows_pad_like_the_augmented_memory(tiny: Path) -> None:
    cfg = tiny_config()
    data = LvdDataset(tiny, cfg)
    np.testing.assert_array_equal(window_indices(np.array([0, 2, 10]), 5), [[0] * 5, [0, 0, 0, 1, 2], [6, 7, 8, 9, 10]])
    # The live memory fed the same states gives the same (states, reference) inputs.
    ep = data.episodes[0]
    mem = AugmentedMemory(cfg, PASSENGER_CAR.max_speed)
    rd = road(ep.route)
    from perception.train.candidate_scores import route_waypoints

    route_xy = route_waypoints(rd, PASSENGER_CAR)
    for k in range(8):
        mem.push(0.1 * k, torch.zeros(4), ep.states[k].astype(float))
    _, states_live, ref_live = mem.inputs(route_xy)
    _, states, ref, c, w = data.sample_window(0, 7)
    np.testing.assert_allclose(states, states_live[0].numpy(), atol=1e-4)
    np.testing.assert_allclose(ref, ref_live[0].numpy(), atol=1e-3)
    assert c == pytest.approx(float(ep.c[7])) and w == pytest.approx(float(ep.w[7]))


def test_split_is_by_episode_and_seeded(tiny: Path) -> None:
    data = LvdDataset(tiny, tiny_config())
    train, val = data.split(0.3, seed=0)
    assert set(train).isdisjoint(val) and sorted(train + val) == [0, 1, 2] and len(val) == 1
    assert data.split(0.3, seed=0) == (train, val)


def test_evaluation_and_validation_seeds_are_refused() -> None:
    with pytest.raises(ValueError, match="not a training seed"):
        episode_plan(["straight"], 1, 1_000_000)
    with pytest.raises(ValueError, match=r"not a training seed.*validation"):
        episode_plan(["straight"], 1, 950_000)
    with pytest.raises(ValueError, match="not a training seed"):
        episode_plan(["straight", "circle"], 4, 899_999)  # the second episode reaches 900_000
    assert len(episode_plan(["straight", "circle"], 2, 899_998)) == 2  # the last two training seeds
    with pytest.raises(KeyError, match="unknown route"):
        episode_plan(["no-such-road"], 1, 0)


def test_evaluation_episodes_render_without_the_check() -> None:
    out = render_episode("straight", 1_000_000, DatasetSettings(max_time=0.5), tiny_config())
    assert len(out["c"]) == 5 and int(out["seed"]) == 1_000_000


def test_generation_resumes_and_names_bad_directories(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"meta\.json"):
        LvdDataset(tmp_path, tiny_config())
    make_tiny_dataset(tmp_path, episodes=1)
    shard = next(tmp_path.glob("episode-*.npz"))
    stamp = shard.stat().st_mtime_ns
    make_tiny_dataset(tmp_path, episodes=2)  # the first shard is kept, the second added
    assert shard.stat().st_mtime_ns == stamp
    assert len(LvdDataset(tmp_path, tiny_config()).episodes) == 2
    with pytest.raises(ValueError, match="reference points"):
        LvdDataset(tmp_path, LvdNetConfig.for_vehicle(PASSENGER_CAR, ref_points=8))


def test_vehicle_routes() -> None:
    assert "indoor-loop" in vehicle_routes("model-car") and "indoor-loop" not in vehicle_routes("passenger-car")
    assert "arc-left-r100" in vehicle_routes("passenger-car")


def test_recovery_data_pushes_the_expert_off_its_line_and_back() -> None:
    clean = render_episode("straight", 5, DatasetSettings(max_time=8.0), tiny_config())
    noisy = render_episode(
        "straight", 5, DatasetSettings(max_time=8.0, steer_noise=0.4, pulse_every=1.0), tiny_config()
    )
    n = min(len(clean["c"]), len(noisy["c"]))
    gap = np.abs(noisy["states"][:n, 1].astype(float) - clean["states"][:n, 1].astype(float))
    assert gap[:20].max() < 1e-6  # the same drive until the first pulse (after 2 s)
    assert gap.max() > 0.2  # pushed off the expert's line by the pulses
    assert noisy["outcome"] != "OFF_ROAD" and np.all(np.isfinite(noisy["c"]))


def test_recovery_data_labels_pilotnet_with_the_noise_free_command() -> None:
    noisy = render_episode(
        "straight", 5, DatasetSettings(max_time=8.0, steer_noise=0.4, pulse_every=1.0), tiny_config()
    )
    actuated = noisy["states"][:, 4].astype(float)
    label = noisy["steer"].astype(float)
    assert label.shape == actuated.shape
    assert np.abs(label - actuated).max() > 0.02  # during pulses the car steers more than the expert asks


def test_the_teacher_is_the_camera_limited_expert_unless_asked(tiny: Path) -> None:
    meta = LvdDataset(tiny, tiny_config()).meta
    assert meta["settings"]["teacher"] == "limited"
    with pytest.raises(ValueError, match="teacher"):
        DatasetSettings(teacher="oracle")


def test_a_dataset_can_span_directories(tiny: Path, tmp_path: Path) -> None:
    """The teacher's dataset and the DAgger rounds' shards train together."""
    more = make_tiny_dataset(tmp_path / "more", episodes=1)
    both = LvdDataset([tiny, more], tiny_config())
    assert len(both.episodes) == len(LvdDataset(tiny, tiny_config()).episodes) + 1
    assert both.meta == LvdDataset(tiny, tiny_config()).meta  # the first directory's settings
    with pytest.raises(ValueError, match="at least one"):
        LvdDataset([], tiny_config())


def test_the_route_map_channel_is_the_one_the_live_path_draws(tiny: Path) -> None:
    """With `route_map` the loaded frames carry a fourth channel drawn from each frame's pose; the
    live path, given that frame's state and the route the daemon gets, feeds the network the same."""
    import dataclasses

    from perception.inference import LvdPerception
    from perception.lvd_net import LvdNet
    from perception.train.candidate_scores import route_waypoints

    cfg = dataclasses.replace(tiny_config(), route_map=True)
    plain, mapped = LvdDataset(tiny, tiny_config()), LvdDataset(tiny, cfg)
    ep, ep_map = plain.episodes[0], mapped.episodes[0]
    assert ep_map.frames.shape == (*ep.frames.shape[:3], 4)
    np.testing.assert_array_equal(ep_map.frames[..., :3], ep.frames)
    assert ep_map.frames[..., 3].mean(axis=(1, 2)).min() > 20  # the road ahead drawn in every frame
    params = params_for(ep.route)
    live = LvdPerception(LvdNet(cfg), cfg, params, num_threads=None)
    route_xy = route_waypoints(road(ep.route), params)
    camera_frame = np.zeros((360, 640, 3), np.uint8)  # the colour channels are not what is compared
    for k in (0, 12, 24):
        live.on_frame(camera_frame, 0.1 * k, ep.states[k].astype(float), route_xy)
        seen = live.last_input
        assert seen is not None and seen.shape == (4, cfg.image_height, cfg.image_width)
        np.testing.assert_allclose(seen[3], to_input(ep_map.frames[k])[3].numpy(), atol=1e-6)


def test_an_lvd_training_can_leave_pilotnets_frames_on_disk(tiny: Path) -> None:
    data = LvdDataset(tiny, tiny_config(), pilot=False)
    assert all(e.pilot is None for e in data.episodes) and len(data) == len(LvdDataset(tiny, tiny_config()))
