"""NVIDIA's PilotNet (Bojarski et al. 2016, "End to End Learning for Self-Driving Cars"), the
paper's end-to-end baseline: one frame -> the front-wheel steering angle and the speed to drive.

Input 66 x 200 YUV (the sky cropped like NVIDIA's, resized), an in-network normalisation layer
(x / 127.5 - 1), five convs (24, 36, 48 5x5 stride 2; 64, 64 3x3), FC 100 / 50 / 10 and two
outputs: steer = steer_scale * tanh(.) in rad, so it stays within the actuator range, and the
speed as a fraction of the vehicle's top speed, sigmoid(.) in [0, 1] (NVIDIA's net steers only;
with a speed output it can slow for a curve and stop for a blocked road). A file written before
the speed output (`speed` missing from its config) loads as steering only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from perception.frames import CROP_TOP, check_image, crop_sky

PILOTNET_HEIGHT = 66  # px
PILOTNET_WIDTH = 200  # px


@dataclass(frozen=True)
class PilotNetConfig:
    steer_scale: float = 0.5  # rad, |steer| < steer_scale (use the vehicle's max_steer)
    yuv: bool = True  # NVIDIA's colour space; False feeds RGB
    speed: bool = True  # a second output: the speed to drive, fraction of the top speed

    def __post_init__(self) -> None:
        if not self.steer_scale > 0.0:
            raise ValueError(f"PilotNetConfig.steer_scale must be > 0, got {self.steer_scale}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PilotNetConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown PilotNetConfig fields {unknown}")
        return cls(**{"speed": False, **d})  # no `speed` key: a file from before the speed output


def pilotnet_preprocess(
    image: NDArray[np.generic], yuv: bool = True, crop_top: float = CROP_TOP
) -> NDArray[np.float32]:
    """RGB uint8 H x W x 3 -> float32 3 x 66 x 200 in [0, 255] (YUV unless yuv=False): the sky crop
    of perception.frames, INTER_AREA resize; the network normalises."""
    img = crop_sky(check_image(image), crop_top)
    small = cv2.resize(img, (PILOTNET_WIDTH, PILOTNET_HEIGHT), interpolation=cv2.INTER_AREA)
    if yuv:
        small = cv2.cvtColor(small, cv2.COLOR_RGB2YUV)
    out: NDArray[np.float32] = np.ascontiguousarray(small.transpose(2, 0, 1), dtype=np.float32)
    return out


class PilotNet(nn.Module):
    """[B, 3, 66, 200] frames (0..255) -> [B, K]: column 0 the steering angle (rad), column 1 (with
    `config.speed`, K = 2) the speed as a fraction of the top speed."""

    def __init__(self, config: PilotNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PilotNetConfig()
        self.features = nn.Sequential(
            nn.Conv2d(3, 24, 5, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(24, 36, 5, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(36, 48, 5, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(48, 64, 3),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, 3),
            nn.ReLU(inplace=True),
            nn.Flatten(),  # 64 x 1 x 18 = 1152
        )
        self.regressor = nn.Sequential(
            nn.Linear(1152, 100),
            nn.ReLU(inplace=True),
            nn.Linear(100, 50),
            nn.ReLU(inplace=True),
            nn.Linear(50, 10),
            nn.ReLU(inplace=True),
            nn.Linear(10, 2 if self.config.speed else 1),
        )

    def forward(self, frames: Tensor) -> Tensor:
        if frames.dim() != 4 or tuple(frames.shape[1:]) != (3, PILOTNET_HEIGHT, PILOTNET_WIDTH):
            raise ValueError(f"PilotNet expects [B, 3, 66, 200], got {tuple(frames.shape)}")
        x = frames * (1.0 / 127.5) - 1.0  # the normalisation layer
        z = self.regressor(self.features(x))
        steer = self.config.steer_scale * torch.tanh(z[:, :1])
        return torch.cat((steer, torch.sigmoid(z[:, 1:])), dim=1)
