"""The vision dynamics network of the paper (its "Learning a Vision Dynamics Model" figure).

Per frame a CNN (64 7x7, 32 5x5, 32 3x3, 32 3x3; strides 4, 2, 2, 1; ReLU) encodes the image into a
feature vector. Over the augmented memory's tau_i steps an LSTM encodes the vehicle states (in
the current vehicle frame) and another LSTM the reference route ahead and behind; per step the
frame features, the state LSTM's output and the route LSTM's final state are concatenated and
projected to a 1536-unit ReLU latent, then by an FC to 1024. Two heads, each an LSTM over that
latent sequence and two FC of 128 (ReLU), give c = c_scale * tanh(.) in 1/m and
w = sigmoid(.) in [0, 1]. A small Q head scores candidate (c, w) pairs given the last latent
(deep Q-learning, the paper's Q*(s, z_d)).

`encode_frames` is the CNN alone, so the live path encodes each frame once and the memory keeps
the features; `forward_features` runs the rest on cached features. The live path goes one step
further: the frame's share of the first latent layer (`frame_projection`, linear in that frame's
features alone) is cached too and `forward_projected` runs the rest: the same arithmetic.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from perception.frames import INPUT_HEIGHT, INPUT_WIDTH, Fovea
from vehicle.camera import CameraGeometry
from vehicle.params import VehicleParams


@dataclass(frozen=True)
class LvdNetConfig:
    """Sizes and scales of the network; saved with its weights (perception.weights)."""

    tau_i: int = 5  # frames / states in the augmented memory
    ref_points: int = 16  # reference-route points over [t - tau_i, t + tau_o]
    state_dim: int = 5  # x, y, heading, speed, steer per step, current vehicle frame
    image_height: int = INPUT_HEIGHT
    image_width: int = INPUT_WIDTH
    latent: int = 1536
    reduced: int = 1024
    head_hidden: int = 128
    state_hidden: int = 64  # state LSTM
    ref_hidden: int = 64  # reference-route LSTM
    feature_grid: tuple[int, int] = (4, 10)  # CNN output pooled to rows x cols (identity at 160 x 64)
    # c = c_scale * tanh(.), 1/m: the tightest route curvature is 0.4 (model car, R 2.5 m); the
    # passenger-car routes stay under 0.034 (R 30 m), use `for_vehicle` to pick per vehicle.
    c_scale: float = 0.5
    length_scale: float = 9.0  # m: positions and the reference are divided by it (~3 s at top speed)
    speed_scale: float = 3.0  # m/s: speeds are divided by it (top speed)
    steer_scale: float = 0.5  # rad: steering angles are divided by it
    # The reference window, in seconds at top speed (see perception.memory.reference_extent).
    ref_back_s: float = 1.0
    ref_ahead_s: float = 3.0
    # Q head and its candidate grid (perception.geometry.candidate_set).
    q_hidden: int = 128
    cand_n_c: int = 9
    cand_n_w: int = 5
    cand_dc_frac: float = 0.0625  # c step as a fraction of c_scale
    cand_dw: float = 0.1
    # the horizon row over the frame height of the camera trained on: the input's foveated layout
    # (perception.frames.Fovea: far obstacles at 2.5x the pixels); None: the uniform 4x frame
    fovea_horizon: float | None = None
    # the free-distance head (`LvdNet.free_distance`): one output per candidate offset, each how far
    # the car can go on that offset before an obstacle, as a fraction of free_range (m, the sight the
    # labels were made for); 0 outputs: no head (the weights trained before it)
    free_outputs: int = 0
    free_range: float = 35.0
    # a fourth input channel, the route's offset map (perception.route_map): where each lateral
    # offset of the route runs in the frame; False: the colour frame alone (the weights before it)
    route_map: bool = False

    def __post_init__(self) -> None:
        positive = ("tau_i", "ref_points", "state_dim", "image_height", "image_width", "latent", "reduced")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"LvdNetConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("c_scale", "length_scale", "speed_scale", "steer_scale"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"LvdNetConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.state_dim < 5:
            raise ValueError("LvdNetConfig.state_dim must be >= 5 (x, y, heading, speed, steer)")
        if self.free_outputs < 0 or not self.free_range > 0.0:
            raise ValueError(
                f"LvdNetConfig needs free_outputs >= 0 and free_range > 0, got {self.free_outputs}, {self.free_range}"
            )
        self.fovea  # noqa: B018 -- a horizon the fovea does not fit round raises here

    @property
    def fovea(self) -> Fovea | None:
        return None if self.fovea_horizon is None else Fovea(self.fovea_horizon)

    @property
    def input_channels(self) -> int:
        """Channels of a network input frame: RGB, and the offset map with `route_map`."""
        return 4 if self.route_map else 3

    @property
    def n_candidates(self) -> int:
        return self.cand_n_c * self.cand_n_w

    @property
    def cand_dc(self) -> float:
        """Candidate curvature step, 1/m."""
        return self.cand_dc_frac * self.c_scale

    @classmethod
    def for_vehicle(cls, params: VehicleParams, **overrides: Any) -> LvdNetConfig:
        """Scales for a vehicle: c_scale from its tightest turn (tan(max_steer) / wheelbase, capped at
        0.5 1/m), speeds by its top speed, lengths by ~3 s at top speed; the foveated input round
        its camera's horizon."""
        kappa_max = math.tan(params.max_steer) / params.wheelbase
        camera = CameraGeometry.for_vehicle(params)
        base: dict[str, Any] = {
            "fovea_horizon": camera.horizon_row / camera.intrinsics.height,
            "c_scale": min(0.5, kappa_max),
            "speed_scale": params.max_speed,
            "length_scale": 3.0 * params.max_speed,
            "steer_scale": params.max_steer,
        }
        base.update(overrides)
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (torch.load(weights_only=True) reads it back)."""
        d = dataclasses.asdict(self)
        d["feature_grid"] = list(self.feature_grid)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LvdNetConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown LvdNetConfig fields {unknown}")
        kw = dict(d)
        if "feature_grid" in kw:
            kw["feature_grid"] = tuple(int(v) for v in kw["feature_grid"])
        return cls(**kw)


class FrameEncoder(nn.Module):
    """The paper's four conv layers (64 7x7, 32 5x5, 32 3x3, 32 3x3), ReLU; strides 4, 2, 2, 1
    (160 x 64 -> 40 x 16 -> 20 x 8 -> 10 x 4 -> 10 x 4): stride 4 on the 7x7 layer cuts the encode
    from about 2.1 to 0.8 ms on one core, which the 5 ms perception budget needs."""

    def __init__(self, grid: tuple[int, int], channels: int = 3) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(channels, 64, 7, stride=4, padding=3),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 32, 5, stride=2, padding=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(32, 32, 3, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(32, 32, 3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(grid),  # fixed feature size whatever the input size
            nn.Flatten(),
        )
        self.grid = tuple(grid)
        self.out_features = 32 * grid[0] * grid[1]

    def forward(self, x: Tensor) -> Tensor:
        convs, pool, flatten = self.layers[:-2], self.layers[-2], self.layers[-1]
        y = convs(x)
        if tuple(y.shape[-2:]) != self.grid:  # at the default input size the map is the grid already
            y = pool(y)
        out: Tensor = flatten(y)
        return out


class _Head(nn.Module):
    """LSTM over the latent sequence, then two FC of `hidden` (ReLU) and one output unit."""

    def __init__(self, inputs: int, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(inputs, hidden, batch_first=True)
        self.fc1 = nn.Linear(hidden, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, seq: Tensor) -> Tensor:
        _, (h, _) = self.lstm(seq)
        out: Tensor = self.out(torch.relu(self.fc2(torch.relu(self.fc1(h[-1]))))).squeeze(-1)
        return out


@dataclass(frozen=True)
class _HeadWeights:
    """Both heads' parameters stacked for the fused computation (2 = c head, w head)."""

    w_ih: Tensor  # [2 * 4H, D] both LSTMs' input weights, c head first
    bias: Tensor  # [2 * 4H] b_ih + b_hh
    w_hh: Tensor  # [2, H, 4H]
    fc: tuple[tuple[Tensor, Tensor], ...]  # ([2, H, H], [2, 1, H]) per hidden FC
    w_out: Tensor  # [2, H, 1]
    b_out: Tensor  # [2, 1, 1]


def _stack_heads(a: _Head, b: _Head) -> _HeadWeights:
    w_ih_a, w_hh_a, b_ih_a, b_hh_a = a.lstm.all_weights[0]
    w_ih_b, w_hh_b, b_ih_b, b_hh_b = b.lstm.all_weights[0]
    return _HeadWeights(
        w_ih=torch.cat((w_ih_a, w_ih_b)),
        bias=torch.cat((b_ih_a + b_hh_a, b_ih_b + b_hh_b)),
        w_hh=torch.stack((w_hh_a.t(), w_hh_b.t())).contiguous(),
        fc=tuple(
            (torch.stack((la.weight.t(), lb.weight.t())).contiguous(), torch.stack((la.bias, lb.bias)).unsqueeze(1))
            for la, lb in ((a.fc1, b.fc1), (a.fc2, b.fc2))
        ),
        w_out=torch.stack((a.out.weight.t(), b.out.weight.t())).contiguous(),
        b_out=torch.stack((a.out.bias, b.out.bias)).unsqueeze(1),
    )


def _fused_heads(seq: Tensor, hw: _HeadWeights, hidden: int, input_proj: nn.Module | None = None) -> Tensor:
    """[2, B] outputs of the two heads on seq [B, T, D] (single-layer LSTMs, zero initial state).
    `input_proj`: computes `seq @ w_ih^T + bias` instead of hw's float weights (int8 inference)."""
    bsz, steps, _ = seq.shape
    # [2, T, B, 4H] input contributions of both LSTMs, all steps in one matmul.
    proj = nn.functional.linear(seq, hw.w_ih, hw.bias) if input_proj is None else input_proj(seq)
    gates_x = proj.view(bsz, steps, 2, 4 * hidden).permute(2, 1, 0, 3)
    h = seq.new_zeros(2, bsz, hidden)
    c = seq.new_zeros(2, bsz, hidden)
    for t in range(steps):  # PyTorch's gate order: input, forget, cell, output
        gates = torch.baddbmm(gates_x[:, t], h, hw.w_hh)
        act = torch.sigmoid(gates)  # i, f, o (the cell gate's sigmoid is unused)
        g = torch.tanh(gates[..., 2 * hidden : 3 * hidden])
        c = torch.addcmul(act[..., hidden : 2 * hidden] * c, act[..., :hidden], g)
        h = act[..., 3 * hidden :] * torch.tanh(c)
    for w, bias in hw.fc:
        h = torch.relu(torch.baddbmm(bias, h, w))
    out: Tensor = torch.baddbmm(hw.b_out, h, hw.w_out).squeeze(-1)
    return out


class LvdNet(nn.Module):
    """The vision dynamics model: (frames, states, reference) over tau_i steps -> (c, w)."""

    def __init__(self, config: LvdNetConfig | None = None) -> None:
        super().__init__()
        cfg = config or LvdNetConfig()
        self.config = cfg
        self.encoder = FrameEncoder(cfg.feature_grid, cfg.input_channels)
        self.feature_dim = self.encoder.out_features
        self.state_lstm = nn.LSTM(cfg.state_dim, cfg.state_hidden, batch_first=True)
        self.ref_lstm = nn.LSTM(2, cfg.ref_hidden, batch_first=True)
        # The 1536-unit layer on the concatenation [features, state LSTM, route LSTM], split into the
        # frame's share and the rest (W [f; s; r] = W_f f + W_sr [s; r]): the frame's share depends on
        # that frame alone, so the live path computes it once per frame and caches it.
        self.project_frame = nn.Linear(self.feature_dim, cfg.latent)
        self.project_context = nn.Linear(cfg.state_hidden + cfg.ref_hidden, cfg.latent, bias=False)
        self.reduce = nn.Linear(cfg.latent, cfg.reduced)
        self.c_head = _Head(cfg.reduced, cfg.head_hidden)
        self.w_head = _Head(cfg.reduced, cfg.head_hidden)
        self._head_cache: tuple[tuple[tuple[int, int], ...], _HeadWeights] | None = None
        # the heads' LSTM input projection in int8 (perception.int8_linear); None: float weights
        self.head_input: nn.Module | None = None
        self.q_latent = nn.Linear(cfg.reduced, cfg.q_hidden)
        self.q_candidate = nn.Linear(2, cfg.q_hidden)
        self.q_out = nn.Sequential(
            nn.ReLU(), nn.Linear(cfg.q_hidden, cfg.q_hidden), nn.ReLU(), nn.Linear(cfg.q_hidden, 1)
        )
        self.free_head: nn.Module | None = None
        if cfg.free_outputs > 0:
            self.free_head = nn.Sequential(
                nn.Linear(cfg.reduced, cfg.q_hidden), nn.ReLU(), nn.Linear(cfg.q_hidden, cfg.free_outputs)
            )
        # Input normalisation (constants of the config, saved with it, not learned).
        scale = torch.ones(cfg.state_dim)
        scale[:2] = cfg.length_scale
        scale[3] = cfg.speed_scale
        scale[4] = cfg.steer_scale
        self.register_buffer("state_scale", 1.0 / scale, persistent=False)

    # -- pieces ---------------------------------------------------------------------------------
    def encode_frames(self, frames: Tensor) -> Tensor:
        """[B, C, h, w] preprocessed frames (C = config.input_channels) -> [B, F] features (what the
        augmented memory caches)."""
        ch = self.config.input_channels
        if frames.dim() != 4 or frames.shape[1] != ch:
            raise ValueError(f"encode_frames expects [B, {ch}, h, w], got {tuple(frames.shape)}")
        return self.encoder(frames)  # type: ignore[no-any-return]

    def frame_projection(self, features: Tensor) -> Tensor:
        """[..., F] frame features -> [..., latent]: the frame's share of the 1536-unit layer (before
        the ReLU), a function of that frame alone (what the live path caches per frame)."""
        out: Tensor = self.project_frame(features)
        return out

    def latent(self, features: Tensor, states: Tensor, reference: Tensor) -> Tensor:
        """[B, T, F], [B, T, state_dim], [B, ref_points, 2] -> [B, T, reduced] latent sequence."""
        self._check(features, states, reference, self.feature_dim)
        return self.latent_projected(self.frame_projection(features), states, reference)

    def latent_projected(self, frame_part: Tensor, states: Tensor, reference: Tensor) -> Tensor:
        """`latent` from cached `frame_projection` outputs [B, T, latent] instead of features."""
        self._check(frame_part, states, reference, self.config.latent)
        scale: Tensor = self.state_scale  # type: ignore[assignment]
        s_seq, _ = self.state_lstm(states * scale)
        _, (h_ref, _) = self.ref_lstm(reference * (1.0 / self.config.length_scale))
        ref = h_ref[-1].unsqueeze(1).expand(-1, frame_part.shape[1], -1)
        hidden = torch.relu(frame_part + self.project_context(torch.cat((s_seq, ref), dim=-1)))
        out: Tensor = torch.relu(self.reduce(hidden))
        return out

    def heads(self, latent: Tensor) -> Tensor:
        """[B, T, reduced] -> [B, 2]: c (1/m) and w in [0, 1].

        Both heads run together: one input projection for the two LSTMs, then their recurrences and
        FC layers batched with bmm over a leading head axis. The same arithmetic as running
        `c_head` and `w_head` (nn.LSTM + nn.Linear) one after the other, in about 0.7 instead of
        1.6 ms at batch 1 (nn.LSTM's per-step overhead; the stacked weights are cached while no
        gradient is recorded); `heads_reference` is that plain form."""
        z = _fused_heads(latent, self._head_weights(), self.config.head_hidden, self.head_input)
        c = self.config.c_scale * torch.tanh(z[0])
        w = torch.sigmoid(z[1])
        return torch.stack((c, w), dim=-1)

    def _head_weights(self) -> _HeadWeights:
        """The stacked head weights; without autograd they are kept until a parameter changes (its
        version counter moves: optimizer steps, load_state_dict) or moves (to(), a new storage)."""
        if torch.is_grad_enabled():
            return _stack_heads(self.c_head, self.w_head)
        params = [*self.c_head.parameters(), *self.w_head.parameters()]
        key = tuple((p.data_ptr(), p._version) for p in params)
        if self._head_cache is None or self._head_cache[0] != key:
            self._head_cache = (key, _stack_heads(self.c_head, self.w_head))
        return self._head_cache[1]

    def heads_reference(self, latent: Tensor) -> Tensor:
        """`heads` computed module by module (the definition; tests check `heads` against it)."""
        c = self.config.c_scale * torch.tanh(self.c_head(latent))
        w = torch.sigmoid(self.w_head(latent))
        return torch.stack((c, w), dim=-1)

    def forward_features(self, features: Tensor, states: Tensor, reference: Tensor) -> Tensor:
        """Cached features [B, T, F] + states [B, T, state_dim] + reference [B, ref_points, 2] -> [B, 2] (c, w)."""
        return self.heads(self.latent(features, states, reference))

    def forward_projected(self, frame_part: Tensor, states: Tensor, reference: Tensor) -> Tensor:
        """`forward_features` from cached `frame_projection` outputs [B, T, latent] -> [B, 2] (c, w)."""
        return self.heads(self.latent_projected(frame_part, states, reference))

    def forward(self, frames: Tensor, states: Tensor, reference: Tensor) -> Tensor:
        """Frames [B, T, C, h, w] + states + reference -> [B, 2] (c in 1/m, w in [0, 1])."""
        if frames.dim() != 5:
            raise ValueError(f"forward expects frames [B, T, C, h, w], got {tuple(frames.shape)}")
        b, t = frames.shape[:2]
        feats = self.encode_frames(frames.reshape(b * t, *frames.shape[2:])).reshape(b, t, -1)
        return self.forward_features(feats, states, reference)

    def q_values(self, latent: Tensor, candidates: Tensor) -> Tensor:
        """Q(s, z_d) of each candidate: latent [B, T, reduced] (the last step is used) or [B, reduced],
        candidates [B, M, 2] (c in 1/m, w) -> [B, M]."""
        z = latent[:, -1] if latent.dim() == 3 else latent
        if candidates.dim() != 3 or candidates.shape[-1] != 2 or candidates.shape[0] != z.shape[0]:
            raise ValueError(f"q_values expects candidates [B, M, 2], got {tuple(candidates.shape)}")
        cand = torch.stack((candidates[..., 0] / self.config.c_scale, 2.0 * candidates[..., 1] - 1.0), dim=-1)
        return self._q(z, cand)

    def _q(self, z: Tensor, descriptors: Tensor) -> Tensor:
        """The Q layers: latent [B, reduced] and normalized candidate descriptors [B, M, 2] -> [B, M]."""
        h = self.q_latent(z).unsqueeze(1) + self.q_candidate(descriptors)
        out: Tensor = self.q_out(h).squeeze(-1)
        return out

    def route_values(self, latent: Tensor, descriptors: Tensor) -> Tensor:
        """Q(s, z_d) of the route-relative candidates (`perception.candidates`): latent [B, T, reduced]
        (the last step is used) or [B, reduced], descriptors [K, 2] or [B, K, 2] from
        `candidate_descriptors` (already in [-1, 1]) -> [B, K] scores (the same Q layers as
        `q_values`, which is told (c, w) instead)."""
        z = latent[:, -1] if latent.dim() == 3 else latent
        d = descriptors.unsqueeze(0).expand(z.shape[0], -1, -1) if descriptors.dim() == 2 else descriptors
        if d.dim() != 3 or d.shape[-1] != 2 or d.shape[0] != z.shape[0]:
            raise ValueError(f"route_values expects descriptors [K, 2] or [B, K, 2], got {tuple(descriptors.shape)}")
        return self._q(z, d.to(z.dtype))

    def free_distance(self, latent: Tensor) -> Tensor:
        """The free-distance head: latent [B, T, reduced] (the last step is used) or [B, reduced] ->
        [B, free_outputs] m in [0, free_range], per candidate offset how far the car can travel on
        it before an obstacle (`perception.train.candidate_scores.free_distances`). ValueError for
        a network without the head."""
        if self.free_head is None:
            raise ValueError("this network has no free-distance head (LvdNetConfig.free_outputs is 0)")
        z = latent[:, -1] if latent.dim() == 3 else latent
        out: Tensor = self.config.free_range * torch.sigmoid(self.free_head(z))
        return out

    def _check(self, features: Tensor, states: Tensor, reference: Tensor, width: int) -> None:
        cfg = self.config
        if features.dim() != 3 or features.shape[-1] != width:
            raise ValueError(f"features must be [B, T, {width}], got {tuple(features.shape)}")
        if states.shape != (*features.shape[:2], cfg.state_dim):
            raise ValueError(f"states must be [B, T, {cfg.state_dim}] like the features, got {tuple(states.shape)}")
        if reference.dim() != 3 or reference.shape[0] != features.shape[0] or reference.shape[-1] != 2:
            raise ValueError(f"reference must be [B, ref_points, 2], got {tuple(reference.shape)}")
