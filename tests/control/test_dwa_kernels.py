"""The DWA planner's compiled clearance kernels give what their numpy formulas give."""

from __future__ import annotations

import numpy as np
import pytest

from control.dwa_geometry import edge_clearance, footprint_clearance
from control.dwa_kernels import nearest_distance_kernel

LENGTH, WIDTH = 4.77, 1.83  # m, the passenger car


def _footprint_numpy(traj: np.ndarray, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The broadcast formula the kernel replaced: a rectangle's signed distance to moving circles."""
    if obs.shape[0] == 0:
        return np.full(traj.shape[:2], np.inf)
    ox = obs[:, 0] + obs[:, 3] * t[:, None]
    oy = obs[:, 1] + obs[:, 4] * t[:, None]
    dx = ox[None] - traj[:, :, None, 0]
    dy = oy[None] - traj[:, :, None, 1]
    c, sn = np.cos(traj[:, :, None, 2]), np.sin(traj[:, :, None, 2])
    qx = np.abs(c * dx + sn * dy) - 0.5 * LENGTH
    qy = np.abs(c * dy - sn * dx) - 0.5 * WIDTH
    d = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0) - obs[:, 2]
    return np.asarray(d.min(axis=2))


def _edge_numpy(traj: np.ndarray, guess: np.ndarray, ref: np.ndarray, half: np.ndarray, search: int) -> np.ndarray:
    offs = np.arange(-search, search + 1)
    idx = np.clip(guess[..., None] + offs, 0, ref.shape[0] - 1)
    d2 = (ref[idx, 0] - traj[..., None, 0]) ** 2 + (ref[idx, 1] - traj[..., None, 1]) ** 2
    near = np.take_along_axis(idx, d2.argmin(axis=-1)[..., None], axis=-1)[..., 0]
    h = ref[near, 2]
    lateral = -np.sin(h) * (traj[..., 0] - ref[near, 0]) + np.cos(h) * (traj[..., 1] - ref[near, 1])
    dh = traj[..., 2] - h
    extent = 0.5 * LENGTH * np.abs(np.sin(dh)) + 0.5 * WIDTH * np.abs(np.cos(dh))
    return np.asarray(half[near] - np.abs(lateral) - extent)


@pytest.mark.parametrize("seed", range(6))
def test_kernels_match_the_numpy_formulas(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_s, n_t, n_k = int(rng.integers(1, 40)), int(rng.integers(1, 30)), int(rng.integers(0, 6))
    traj = rng.normal(size=(n_s, n_t, 3)) * [10.0, 3.0, 0.5]
    obs = np.c_[rng.normal(size=(n_k, 2)) * [10.0, 3.0], rng.uniform(0.2, 2.0, n_k), rng.normal(size=(n_k, 2))]
    t = np.arange(n_t) * 0.1
    np.testing.assert_allclose(
        footprint_clearance(traj, obs, t, LENGTH, WIDTH), _footprint_numpy(traj, obs, t), atol=1e-12
    )
    s = np.arange(120) * 0.5 - 20.0
    ref = np.c_[s, 2.0 * np.sin(s / 15.0), np.arctan(np.cos(s / 15.0) * 2.0 / 15.0)]
    half = rng.uniform(1.5, 4.0, s.size)
    guess = rng.integers(-5, s.size + 5, size=(n_s, n_t))  # out of range too: clamped like np.clip
    np.testing.assert_allclose(
        edge_clearance(traj, guess, ref, half, LENGTH, WIDTH, 6), _edge_numpy(traj, guess, ref, half, 6), atol=1e-12
    )
    to = rng.normal(size=(int(rng.integers(1, 50)), 2)) * 5.0
    pts = traj[:, -1, :2]
    want = np.sqrt(((pts[:, None, :] - to[None, :, :]) ** 2).sum(axis=-1)).min(axis=1)
    np.testing.assert_allclose(nearest_distance_kernel(np.ascontiguousarray(pts), to), want, atol=1e-12)


def test_no_obstacles_is_infinitely_clear() -> None:
    traj = np.zeros((3, 4, 3))
    assert np.all(np.isinf(footprint_clearance(traj, np.zeros((0, 5)), np.arange(4) * 0.1, LENGTH, WIDTH)))
    assert np.all(np.isinf(nearest_distance_kernel(np.zeros((2, 2)), np.zeros((0, 2)))))
