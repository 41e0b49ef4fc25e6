"""The paper's Augmented Memory: the last tau_i frames' CNN features with the vehicle states they
were taken at, and the reference route around the vehicle, as network inputs.

Each frame is encoded once (LvdNet.encode_frames) and its per-frame vector is kept here, so the
LSTMs see the whole sequence without re-encoding it. The memory does not interpret the vector:
training and tests push CNN features; the live path (perception.inference) pushes the features'
share of the first latent layer (LvdNet.frame_projection), one step further along the same
arithmetic. Until tau_i frames have arrived the sequence is
padded by repeating the oldest entry. The pure helpers (`reference_window`, `states_in_frame`,
`memory_inputs`, `history_indices`) are what training uses offline, so the live path and the
training data build their inputs with the same code.

States are (x, y, heading, speed, steer): world-frame pose (m, rad), speed (m/s), front-wheel
angle (rad). Network inputs are in the current vehicle frame (see perception.geometry).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor

from perception.geometry import Pose, to_vehicle
from perception.lvd_net import LvdNetConfig
from perception.route_line import polyline, project, sample

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def reference_window(route_xy: ArrayLike, pose: Pose, back_m: float, ahead_m: float, n: int) -> FloatArray:
    """[n, 2] reference-route points in the vehicle frame of `pose`, evenly spaced in arc length
    over [s0 - back_m, s0 + ahead_m] where s0 is the vehicle's projection on the route (world
    frame polyline [K, 2]). Loops (the ends within a segment of each other) wrap; open routes
    are extended straight beyond their ends."""
    if n < 2:
        raise ValueError(f"reference_window needs n >= 2, got {n}")
    if back_m < 0.0 or ahead_m <= 0.0:
        raise ValueError(f"need back_m >= 0 and ahead_m > 0, got {back_m}, {ahead_m}")
    line = polyline(route_xy)
    p = np.asarray(pose, dtype=float).reshape(-1)
    s0 = project(line, float(p[0]), float(p[1]))
    pts = sample(line, np.linspace(s0 - back_m, s0 + ahead_m, n))
    return to_vehicle(pts, p)


def reference_extent(config: LvdNetConfig, max_speed: float) -> tuple[float, float]:
    """(back_m, ahead_m) of the reference window: [t - tau_i, t + tau_o] as distances at top speed
    (config.ref_back_s, config.ref_ahead_s seconds), so its extent does not depend on the speed."""
    return config.ref_back_s * max_speed, config.ref_ahead_s * max_speed


def states_in_frame(states_world: ArrayLike, pose: Pose, state_dim: int = 5) -> FloatArray:
    """[T, >= 5] world-frame states (x, y, heading, speed, steer) -> [T, state_dim] in the vehicle
    frame of `pose` (pose relative, heading wrapped; speed and steer unchanged; extra columns 0)."""
    st = np.asarray(states_world, dtype=float)
    if st.ndim != 2 or st.shape[1] < 5:
        raise ValueError(f"states must be [T, 5] (x, y, heading, speed, steer), got shape {st.shape}")
    out = np.zeros((len(st), state_dim))
    out[:, :3] = to_vehicle(st[:, :3], pose)
    out[:, 3:5] = st[:, 3:5]
    return out


def memory_inputs(
    states_world: ArrayLike, route_xy: ArrayLike, config: LvdNetConfig, max_speed: float, pose: Pose | None = None
) -> tuple[FloatArray, FloatArray]:
    """(states [T, state_dim], reference [ref_points, 2]) in the vehicle frame of `pose` (default:
    the newest state's pose): the network's non-image inputs, live and in training alike."""
    st = np.asarray(states_world, dtype=float)
    here = st[-1, :3] if pose is None else np.asarray(pose, dtype=float)
    back, ahead = reference_extent(config, max_speed)
    return (
        states_in_frame(st, here, config.state_dim),
        reference_window(route_xy, here, back, ahead, config.ref_points),
    )


def history_indices(i: int, tau_i: int, stride: int = 1) -> IntArray:
    """Indices of sample i's memory, oldest first: i - (tau_i - 1) stride, ..., i, the ones before
    0 replaced by 0 (the memory's padding: repeat the oldest available entry)."""
    idx: IntArray = np.maximum(i - stride * np.arange(tau_i - 1, -1, -1), 0)
    return idx


@dataclass(frozen=True)
class _Entry:
    stamp: float
    features: Tensor
    state: FloatArray


class AugmentedMemory:
    """Time-ordered buffer of the last tau_i (stamp, frame features, vehicle state) entries."""

    def __init__(self, config: LvdNetConfig, max_speed: float, max_gap_s: float | None = None) -> None:
        if max_speed <= 0.0:
            raise ValueError(f"max_speed must be positive, got {max_speed}")
        self.config = config
        self.max_speed = max_speed
        self.max_gap_s = max_gap_s  # a longer gap between frames empties the memory first (stale history)
        self._entries: deque[_Entry] = deque(maxlen=config.tau_i)

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def ready(self) -> bool:
        """tau_i entries held (before that, `inputs` pads by repeating the oldest)."""
        return len(self._entries) == self.config.tau_i

    @property
    def stamps(self) -> list[float]:
        return [e.stamp for e in self._entries]

    @property
    def last_stamp(self) -> float | None:
        return self._entries[-1].stamp if self._entries else None

    def clear(self) -> None:
        self._entries.clear()

    def push(self, stamp: float, features: Tensor, state: Sequence[float] | FloatArray) -> None:
        """Add one frame's features [F] and the state (x, y, heading, speed, steer, world frame) at
        its stamp (s). Stamps must increase; bad input raises ValueError and leaves the memory as is."""
        if not math.isfinite(stamp):
            raise ValueError(f"non-finite stamp {stamp}")
        st = np.asarray(state, dtype=float).reshape(-1)
        if st.shape[0] != 5 or not np.all(np.isfinite(st)):
            raise ValueError(f"state must be 5 finite values (x, y, heading, speed, steer), got {st.tolist()}")
        if features.dim() != 1:
            raise ValueError(f"features must be one frame's vector [F], got shape {tuple(features.shape)}")
        if self._entries:
            if self._entries[0].features.shape != features.shape:
                raise ValueError(
                    f"features changed size: {tuple(features.shape)} after {tuple(self._entries[0].features.shape)}"
                )
            last = self._entries[-1].stamp
            if stamp <= last:
                raise ValueError(f"stamp {stamp:.6f} s is not after the previous frame's {last:.6f} s")
            if self.max_gap_s is not None and stamp - last > self.max_gap_s:
                self._entries.clear()
        self._entries.append(_Entry(float(stamp), features.detach(), st))

    def padded(self) -> list[_Entry]:
        """tau_i entries, oldest first, the oldest repeated in front while not ready."""
        if not self._entries:
            raise ValueError("the augmented memory is empty: push a frame first")
        entries = list(self._entries)
        return [entries[0]] * (self.config.tau_i - len(entries)) + entries

    def inputs(self, route_xy_world: ArrayLike, pose: Pose | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """(features [1, T, F], states [1, T, state_dim], reference [1, ref_points, 2]) float32, states
        and reference in the vehicle frame of `pose` (default: the newest state's pose)."""
        entries = self.padded()
        feats = torch.stack([e.features for e in entries]).unsqueeze(0)
        states_world = np.stack([e.state for e in entries])
        states, ref = memory_inputs(states_world, route_xy_world, self.config, self.max_speed, pose)
        return (
            feats,
            torch.from_numpy(states.astype(np.float32)).unsqueeze(0),
            torch.from_numpy(ref.astype(np.float32)).unsqueeze(0),
        )
