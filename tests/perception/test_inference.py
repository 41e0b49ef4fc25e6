"""The live perception path on real rendered camera frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.inference import LvdPerception, NonFiniteOutputError, PerceptionError, PilotNetPerception
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.pilotnet import PilotNet, PilotNetConfig
from vehicle.params import MODEL_CAR
from vehicle.sim.render import Camera
from vehicle.sim.routes import road
from vehicle.sim.world import make_world, training_seeds

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/perception/conftest.py


Frame = tuple[np.ndarray, float, np.ndarray]


@pytest.fixture(scope="module")
def drive() -> tuple[list[Frame], np.ndarray]:
    """Seven frames along the model-car S-bend (centreline poses at 1.5 m/s, 10 Hz) and the route."""
    r = road("model-s-bend")
    world = make_world(r, MODEL_CAR, training_seeds(1)[0])
    cam = Camera.for_vehicle(MODEL_CAR)
    frames: list[Frame] = []
    for k in range(7):
        t = 0.1 * k
        x, y, h = (float(v) for v in r.pose_at(1.0 + 1.5 * t))
        img = cam.render_world(world, (x, y, h), t, frame=k)
        assert img.shape == (360, 640, 3) and img.dtype == np.uint8
        frames.append((img, t, np.array([x, y, h, 1.5, 0.05])))
    return frames, r.to_waypoints(0.25)[:, :2]


@pytest.fixture(scope="module")
def net() -> LvdNet:
    torch.manual_seed(0)
    return LvdNet(LvdNetConfig.for_vehicle(MODEL_CAR, tau_i=4)).eval()


def test_on_frame_gives_finite_c_and_w_in_range(drive: tuple[list[Frame], np.ndarray], net: LvdNet) -> None:
    frames, route = drive
    p = LvdPerception(net, net.config, MODEL_CAR, num_threads=None)
    outs = [p.on_frame(img, t, st, route) for img, t, st in frames]
    for o in outs:
        assert np.isfinite(o.c) and np.isfinite(o.w)
        assert abs(o.c) <= net.config.c_scale and 0.0 <= o.w <= 1.0
        assert o.latency_s > 0 and o.features_cached
    assert [o.ready for o in outs] == [False, False, False, True, True, True, True]
    assert outs[-1].stamp == frames[-1][1] and p.frames == 7
    scores = p.candidates()
    assert scores.candidates.shape == (net.config.n_candidates, 2) and scores.q.shape == (net.config.n_candidates,)
    assert np.all(np.isfinite(scores.q)) and 0 <= scores.best < len(scores.q)


def test_feature_cache_equals_re_encoding_every_frame(drive: tuple[list[Frame], np.ndarray], net: LvdNet) -> None:
    frames, route = drive
    cached = LvdPerception(net, None, MODEL_CAR, num_threads=None)
    peer = LvdPerception(net, None, MODEL_CAR, num_threads=None, reencode=True)
    for img, t, st in frames:
        a, b = cached.on_frame(img, t, st, route), peer.on_frame(img, t, st, route)
        assert not b.features_cached
        assert np.allclose((a.c, a.w), (b.c, b.w), rtol=1e-5, atol=1e-6)


def test_the_cache_matches_the_network_on_the_whole_sequence(
    drive: tuple[list[Frame], np.ndarray], net: LvdNet
) -> None:
    """on_frame over a sequence == LvdNet.forward on the stacked frames with the memory's inputs."""
    from perception.frames import preprocess_batch
    from perception.memory import memory_inputs

    frames, route = drive
    tau = net.config.tau_i
    p = LvdPerception(net, None, MODEL_CAR, num_threads=None)
    out = [p.on_frame(img, t, st, route) for img, t, st in frames][-1]
    last = frames[-tau:]
    x = torch.from_numpy(preprocess_batch([f[0] for f in last], fovea=net.config.fovea)).unsqueeze(0)
    st, ref = memory_inputs(np.stack([f[2] for f in last]), route, net.config, MODEL_CAR.max_speed)
    with torch.no_grad():
        full = net(x, torch.from_numpy(st).float().unsqueeze(0), torch.from_numpy(ref).float().unsqueeze(0))[0]
    assert np.allclose((out.c, out.w), full.numpy(), rtol=1e-5, atol=1e-6)


def test_bad_input_is_rejected_and_counted(drive: tuple[list[Frame], np.ndarray], net: LvdNet) -> None:
    frames, route = drive
    img, t, st = frames[0]
    p = LvdPerception(net, None, MODEL_CAR, num_threads=None)
    p.on_frame(img, t, st, route)
    with pytest.raises(PerceptionError, match="not after"):
        p.on_frame(img, t, st, route)
    with pytest.raises(PerceptionError, match="finite"):
        p.on_frame(img, t + 1, np.array([0.0, np.nan, 0.0, 0.0, 0.0]), route)
    with pytest.raises(PerceptionError, match="uint8"):
        p.on_frame(img.astype(np.float32), t + 1, st, route)
    with pytest.raises(PerceptionError):
        p.on_frame(img, t + 1, st, np.zeros((1, 2)))
    assert p.errors == {"bad_stamp": 1, "bad_input": 2, "bad_route": 1}
    assert p.on_frame(img, t + 2, st, route).ready is False  # still works after the rejections


def test_non_finite_output_raises(drive: tuple[list[Frame], np.ndarray]) -> None:
    frames, route = drive
    broken = LvdNet(LvdNetConfig(tau_i=2)).eval()
    with torch.no_grad():
        broken.c_head.out.bias.fill_(float("nan"))
    p = LvdPerception(broken, None, MODEL_CAR, num_threads=None)
    img, t, st = frames[0]
    with pytest.raises(NonFiniteOutputError):
        p.on_frame(img, t, st, route)
    assert p.errors["non_finite"] == 1


def test_pilotnet_perception(drive: tuple[list[Frame], np.ndarray]) -> None:
    frames, _ = drive
    torch.manual_seed(0)
    p = PilotNetPerception(PilotNet(PilotNetConfig(steer_scale=MODEL_CAR.max_steer)), num_threads=None)
    steer, speed = p.on_frame(frames[0][0], 0.0)
    assert np.isfinite(steer) and abs(steer) <= MODEL_CAR.max_steer
    assert speed is not None and 0.0 <= speed <= 1.0
    with pytest.raises(PerceptionError):
        p.on_frame(np.zeros((4, 4), np.uint8), 0.1)


def test_a_rejected_route_leaves_the_memory_alone(drive: tuple[list[Frame], np.ndarray], net: LvdNet) -> None:
    frames, route = drive
    p = LvdPerception(net, None, MODEL_CAR, num_threads=None)
    img, t, st = frames[0]
    with pytest.raises(PerceptionError):
        p.on_frame(img, t, st, np.array([[0.0, 0.0], [np.inf, 0.0]]))
    assert len(p.memory) == 0
    p.on_frame(img, t, st, route)  # the same stamp is accepted: the rejected frame was not kept
    p.on_frame(frames[1][0], t + 5.0, frames[1][2], route)  # a 5 s gap: the stale history is dropped
    assert len(p.memory) == 1
