"""int8 inference of the LVD network's large layers: close to float32, never changes the source net."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from control.policies.factory import DEFAULT_LVD_WEIGHTS, build_policy
from perception.inference import LvdPerception
from perception.int8_linear import DynamicInt8Linear, available, quantize_for_inference
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.weights import load_lvd
from vehicle.params import MODEL_CAR, preset
from vehicle.sim.render import Camera
from vehicle.sim.routes import road
from vehicle.sim.world import make_world, training_seeds

pytestmark = pytest.mark.skipif(not available(), reason="no x86/fbgemm quantized engine in this torch build")


@pytest.mark.parametrize("bias", [True, False])
def test_int8_linear_is_close_to_the_float_layer(bias: bool) -> None:
    torch.manual_seed(0)
    layer = nn.Linear(300, 200, bias=bias)
    x = torch.randn(5, 300)
    q = DynamicInt8Linear(layer.weight, layer.bias)
    with torch.no_grad():
        ref, out = layer(x), q(x)
    assert out.shape == ref.shape
    assert float((out - ref).abs().max()) <= 0.02 * float(ref.abs().max())
    assert float((out - ref).abs().max()) > 0.0  # it is int8 arithmetic, not the float layer again
    assert q(x[0]).shape == (200,)  # any leading shape, as nn.Linear


def test_quantized_copy_matches_the_network_and_leaves_it_alone() -> None:
    torch.manual_seed(1)
    net = LvdNet(LvdNetConfig.for_vehicle(MODEL_CAR, tau_i=4)).eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    qnet = quantize_for_inference(net)
    assert isinstance(net.project_frame, nn.Linear) and net.head_input is None  # the source is untouched
    assert isinstance(qnet.project_frame, DynamicInt8Linear) and isinstance(qnet.reduce, DynamicInt8Linear)
    assert isinstance(qnet.head_input, DynamicInt8Linear)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    cfg = net.config
    frames = torch.rand(2, cfg.tau_i, 3, cfg.image_height, cfg.image_width)
    states = torch.randn(2, cfg.tau_i, cfg.state_dim)
    reference = torch.randn(2, cfg.ref_points, 2)
    with torch.inference_mode():
        ref, out = net(frames, states, reference), qnet(frames, states, reference)
    assert torch.allclose(out, ref, atol=5e-3), (out, ref)


@pytest.mark.skipif(not DEFAULT_LVD_WEIGHTS.exists(), reason="no shipped LVD weights")
def test_shipped_network_in_int8_follows_float_on_rendered_frames() -> None:
    params = preset("passenger-car")
    net, _ = load_lvd(DEFAULT_LVD_WEIGHTS)
    r = road("s-bend")
    world = make_world(r, params, training_seeds(1)[0])
    cam = Camera.for_vehicle(params)
    route = r.to_waypoints(0.5 * params.length)[:, :2]
    fp = LvdPerception(net, None, params, num_threads=1)
    q8 = LvdPerception(quantize_for_inference(net), None, params, num_threads=1)
    diffs = []
    for k in range(12):
        t = 0.1 * k
        x, y, h = (float(v) for v in r.pose_at(5.0 + 10.0 * t))
        img = cam.render_world(world, (x, y, h), t, frame=k)
        state = np.array([x, y, h, 10.0, 0.0])
        a, b = fp.on_frame(img, t, state, route), q8.on_frame(img, t, state, route)
        diffs.append((abs(a.c - b.c), abs(a.w - b.w)))
    d = np.array(diffs)
    assert d[:, 0].max() < 2e-4 and d[:, 1].max() < 3e-3, d.max(axis=0)


@pytest.mark.skipif(not DEFAULT_LVD_WEIGHTS.exists(), reason="no shipped LVD weights")
def test_build_policy_uses_int8_unless_told_not_to() -> None:
    params = preset("passenger-car")
    on = build_policy("lvd-nmpc", params).policy
    off = build_policy("lvd-nmpc", params, int8=False).policy
    assert isinstance(on.perception.net.reduce, DynamicInt8Linear)  # type: ignore[attr-defined]
    assert isinstance(off.perception.net.reduce, nn.Linear)  # type: ignore[attr-defined]


def test_available_only_on_cpu() -> None:
    assert available("cpu")
    assert not available("meta")


@pytest.mark.skipif(not DEFAULT_LVD_WEIGHTS.exists(), reason="no shipped LVD weights")
def test_policies_decode_camera_frames_at_their_own_scale() -> None:
    """LVD-NMPC with a uniform input decodes a 640 x 360 JPEG at 1/4 in the DCT domain (its 160 x 64
    input after the sky crop), unless `dct_decode` is off; the shipped foveated input needs the
    full-size frame (its far road at 1.25 rows a pixel); the detector and PilotNet keep full-size
    frames."""
    from control.policies.interface import decode_camera_frame
    from control.policies.lvd_nmpc import LvdNmpcPolicy
    from perception.frames import encode_jpeg

    params = preset("passenger-car")
    shipped = build_policy("lvd-nmpc", params).policy
    assert isinstance(shipped, LvdNmpcPolicy)
    on = LvdNmpcPolicy(params, shipped.perception, input_size=(160, 64))  # a uniform network's decoding
    off = build_policy("lvd-nmpc", params, dct_decode=False).policy
    assert on.decode_scale(640, 360) == 4 and off.decode_scale(640, 360) == 1
    assert shipped.decode_scale(640, 360) == 1  # foveated
    for other in ("dwa-nmpc", "pilotnet"):
        assert build_policy(other, params).policy.decode_scale(640, 360) == 1
    rgb = np.zeros((360, 640, 3), dtype=np.uint8)
    rgb[:, :, 0] = 200
    jpeg = encode_jpeg(rgb)
    assert decode_camera_frame(on, jpeg, "jpeg", 640, 360).shape == (90, 160, 3)
    assert decode_camera_frame(off, jpeg, "jpeg", 640, 360).shape == (360, 640, 3)
    assert decode_camera_frame(on, rgb.tobytes(), "rgb8", 640, 360).shape == (360, 640, 3)  # raw: as sent
    with pytest.raises(ValueError):
        decode_camera_frame(on, b"garbage", "jpeg", 640, 360)
