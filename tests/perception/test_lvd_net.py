"""The LVD network: shapes, ranges, the fused heads and the Q head."""

from __future__ import annotations

import pytest
import torch

from perception.frames import INPUT_HEIGHT, INPUT_WIDTH
from perception.lvd_net import LvdNet, LvdNetConfig
from vehicle.params import MODEL_CAR, PASSENGER_CAR

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/perception/conftest.py


@pytest.fixture(scope="module")
def net() -> LvdNet:
    torch.manual_seed(0)
    return LvdNet(LvdNetConfig(c_scale=0.3)).eval()


def _inputs(net: LvdNet, b: int = 2, t: int = 5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    cfg = net.config
    frames = torch.rand(b, t, 3, INPUT_HEIGHT, INPUT_WIDTH, generator=g) * 2 - 1
    states = torch.randn(b, t, cfg.state_dim, generator=g)
    ref = torch.randn(b, cfg.ref_points, 2, generator=g) * 5
    return frames, states, ref


def test_shapes_and_output_ranges(net: LvdNet) -> None:
    frames, states, ref = _inputs(net)
    feats = net.encode_frames(frames[:, 0])
    assert feats.shape == (2, net.feature_dim)
    with torch.no_grad():
        out = net(frames, states, ref)
        lat = net.latent(net.encode_frames(frames.flatten(0, 1)).view(2, 5, -1), states, ref)
    assert out.shape == (2, 2) and lat.shape == (2, 5, 1024)
    assert torch.all(out[:, 0].abs() <= 0.3) and torch.all((out[:, 1] >= 0) & (out[:, 1] <= 1))


def test_forward_equals_encode_then_forward_features(net: LvdNet) -> None:
    frames, states, ref = _inputs(net)
    with torch.no_grad():
        feats = torch.stack([net.encode_frames(frames[:, k]) for k in range(5)], dim=1)
        assert torch.allclose(net(frames, states, ref), net.forward_features(feats, states, ref), atol=1e-6)


def test_fused_heads_equal_the_plain_modules(net: LvdNet) -> None:
    lat = torch.randn(3, 5, 1024)
    with torch.no_grad():
        assert torch.allclose(net.heads(lat), net.heads_reference(lat), atol=1e-5)


def test_gradients_reach_every_parameter_used_by_c_and_w() -> None:
    torch.manual_seed(0)
    small = LvdNet(LvdNetConfig(latent=64, reduced=32, head_hidden=16, tau_i=3, ref_points=4))
    frames, states, ref = _inputs(small, b=2, t=3)
    small(frames, states, ref).sum().backward()
    missing = [n for n, p in small.named_parameters() if not n.startswith("q_") and p.grad is None]
    assert missing == []


def test_output_depends_on_the_frames_the_states_and_the_reference(net: LvdNet) -> None:
    frames, states, ref = _inputs(net, b=1)
    with torch.no_grad():
        base = net(frames, states, ref)
        assert not torch.allclose(base, net(frames.flip(-1), states, ref))
        assert not torch.allclose(base, net(frames, states * 2, ref))
        assert not torch.allclose(base, net(frames, states, ref.flip(1)))


def test_q_values_shape_and_candidate_dependence(net: LvdNet) -> None:
    lat = torch.randn(2, 5, 1024)
    cands = torch.rand(2, 7, 2)
    q = net.q_values(lat, cands)
    assert q.shape == (2, 7)
    assert torch.allclose(net.q_values(lat[:, -1], cands), q)
    assert not torch.allclose(q[:, 0], q[:, 1])
    with pytest.raises(ValueError):
        net.q_values(lat, torch.rand(2, 7, 3))


def test_bad_shapes_raise(net: LvdNet) -> None:
    frames, states, ref = _inputs(net)
    feats = torch.randn(2, 5, net.feature_dim)
    with pytest.raises(ValueError):
        net.forward_features(feats, states[:, :4], ref)
    with pytest.raises(ValueError):
        net.forward_features(feats[..., :10], states, ref)
    with pytest.raises(ValueError):
        net.encode_frames(frames)


def test_config_for_vehicle_and_dict_round_trip() -> None:
    car = LvdNetConfig.for_vehicle(PASSENGER_CAR)
    assert 0.15 < car.c_scale < 0.25 and car.speed_scale == PASSENGER_CAR.max_speed
    assert LvdNetConfig.for_vehicle(MODEL_CAR).c_scale == 0.5  # capped: covers the R 2.5 m model-car bend
    assert LvdNetConfig.from_dict(car.to_dict()) == car
    assert car.n_candidates == car.cand_n_c * car.cand_n_w
    with pytest.raises(ValueError):
        LvdNetConfig(tau_i=0)
    with pytest.raises(ValueError):
        LvdNetConfig.from_dict({"nope": 1})


def test_cached_head_weights_follow_parameter_changes() -> None:
    torch.manual_seed(0)
    net = LvdNet(LvdNetConfig(latent=64, reduced=32, head_hidden=16)).eval()
    lat = torch.randn(2, 5, 32)
    with torch.inference_mode():
        before = net.heads(lat)
    with torch.no_grad():
        net.w_head.out.bias.add_(1.0)  # in place, as an optimizer step or load_state_dict does
        after = net.heads(lat)
        assert not torch.allclose(before[:, 1], after[:, 1])
        assert torch.allclose(after, net.heads_reference(lat), atol=1e-6)


def test_other_input_sizes_are_pooled_to_the_feature_grid(net: LvdNet) -> None:
    with torch.no_grad():
        assert net.encode_frames(torch.zeros(1, 3, 90, 160)).shape == (1, net.feature_dim)
        assert net.encode_frames(torch.zeros(1, 3, 64, 160)).shape == (1, net.feature_dim)


def test_the_route_map_is_a_fourth_input_channel(net: LvdNet) -> None:
    """`route_map` widens the first layer to four channels; the config says so and the frames of
    the other kind are refused by name, either way round."""
    cfg = LvdNetConfig(c_scale=0.3, route_map=True)
    assert cfg.input_channels == 4 and net.config.input_channels == 3
    assert LvdNetConfig.from_dict(cfg.to_dict()) == cfg
    torch.manual_seed(0)
    mapped = LvdNet(cfg).eval()
    frames, states, ref = _inputs(net)
    with_map = torch.cat((frames, frames[:, :, :1]), dim=2)
    with torch.no_grad():
        assert mapped(with_map, states, ref).shape == (2, 2)
        moved = with_map.clone()
        moved[:, :, 3] = -moved[:, :, 3]
        assert not torch.allclose(mapped(with_map, states, ref), mapped(moved, states, ref))  # the map counts
    with pytest.raises(ValueError, match=r"\[B, 4, h, w\]"):
        mapped.encode_frames(frames[:, 0])
    with pytest.raises(ValueError, match=r"\[B, 3, h, w\]"):
        net.encode_frames(with_map[:, 0])
