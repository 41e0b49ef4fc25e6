"""PilotNet: preprocessing and shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.pilotnet import PILOTNET_HEIGHT, PILOTNET_WIDTH, PilotNet, PilotNetConfig, pilotnet_preprocess

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/perception/conftest.py


def test_preprocess_shape_and_yuv() -> None:
    img = np.zeros((360, 640, 3), dtype=np.uint8)
    img[..., 1] = 255  # green
    x = pilotnet_preprocess(img)
    assert x.shape == (3, PILOTNET_HEIGHT, PILOTNET_WIDTH) and x.dtype == np.float32
    # YUV of pure green: Y = 0.587 * 255 ~ 150.
    assert x[0].mean() == pytest.approx(150, abs=2)
    rgb = pilotnet_preprocess(img, yuv=False)
    assert np.all(rgb[1] == 255) and np.all(rgb[0] == 0)


def test_forward_shape_steer_and_speed_range() -> None:
    torch.manual_seed(0)
    net = PilotNet(PilotNetConfig(steer_scale=0.4)).eval()
    x = torch.rand(3, 3, PILOTNET_HEIGHT, PILOTNET_WIDTH) * 255
    with torch.no_grad():
        out = net(x)
    assert out.shape == (3, 2) and torch.all(out[:, 0].abs() <= 0.4)
    assert torch.all((out[:, 1] >= 0.0) & (out[:, 1] <= 1.0))  # the speed, a fraction of the top speed
    with pytest.raises(ValueError):
        net(torch.rand(1, 3, 64, 64))


def test_a_file_from_before_the_speed_output_steers_only() -> None:
    old = PilotNetConfig.from_dict({"steer_scale": 0.4, "yuv": True})  # no `speed` key
    assert old.speed is False and PilotNetConfig.from_dict(PilotNetConfig().to_dict()).speed is True
    with torch.no_grad():
        out = PilotNet(old).eval()(torch.rand(2, 3, PILOTNET_HEIGHT, PILOTNET_WIDTH) * 255)
    assert out.shape == (2, 1)
    with pytest.raises(ValueError, match="unknown"):
        PilotNetConfig.from_dict({"steer_scale": 0.4, "throttle": True})


def test_parameter_count_is_nvidias() -> None:
    n = sum(p.numel() for p in PilotNet().parameters())
    assert 250_000 < n < 260_000  # ~252k weights, as in Bojarski et al.
