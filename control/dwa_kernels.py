"""Compiled (numba) kernels of the DWA planner's clearance checks (`control.dwa_geometry`).

The numpy versions broadcast [samples x steps x obstacles] (or x search window) arrays through a
dozen temporaries each call: ~3 ms of a DWA-NMPC control step of ~9 ms, and all of it holding the
GIL, which the daemon's simulator and Zenoh threads then wait for. These are the same arithmetic as
plain loops (one pass, no temporaries) that release the GIL. Compiled on first use and cached next
to this file like `control.mpc.kernels` (generic CPU, so the cache is portable).
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("NUMBA_CPU_NAME", "generic")  # before numba reads its configuration

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@njit(cache=True, nogil=True)
def footprint_clearance_kernel(
    traj: FloatArray, obs: FloatArray, t: FloatArray, length: float, width: float
) -> FloatArray:  # pragma: no cover - compiled; tested through control.dwa_geometry
    n_s, n_t = traj.shape[0], traj.shape[1]
    out = np.full((n_s, n_t), np.inf)
    half_l, half_w = 0.5 * length, 0.5 * width
    for k in range(obs.shape[0]):
        for j in range(n_t):
            ox = obs[k, 0] + obs[k, 3] * t[j]
            oy = obs[k, 1] + obs[k, 4] * t[j]
            for i in range(n_s):
                dx = ox - traj[i, j, 0]
                dy = oy - traj[i, j, 1]
                c, sn = math.cos(traj[i, j, 2]), math.sin(traj[i, j, 2])
                qx = abs(c * dx + sn * dy) - half_l
                qy = abs(c * dy - sn * dx) - half_w
                d = math.hypot(max(qx, 0.0), max(qy, 0.0)) + min(max(qx, qy), 0.0) - obs[k, 2]
                if d < out[i, j]:
                    out[i, j] = d
    return out


@njit(cache=True, nogil=True)
def edge_clearance_kernel(
    traj: FloatArray,
    guess: IntArray,
    ref: FloatArray,
    half_width: FloatArray,
    length: float,
    width: float,
    search: int,
) -> FloatArray:  # pragma: no cover - compiled; tested through control.dwa_geometry
    n_s, n_t = traj.shape[0], traj.shape[1]
    last = ref.shape[0] - 1
    out = np.empty((n_s, n_t))
    for i in range(n_s):
        for j in range(n_t):
            x, y = traj[i, j, 0], traj[i, j, 1]
            best, near = np.inf, 0
            for o in range(-search, search + 1):  # the first nearest, as argmin
                m = min(max(guess[i, j] + o, 0), last)
                d2 = (ref[m, 0] - x) ** 2 + (ref[m, 1] - y) ** 2
                if d2 < best:
                    best, near = d2, m
            h = ref[near, 2]
            lateral = -math.sin(h) * (x - ref[near, 0]) + math.cos(h) * (y - ref[near, 1])
            dh = traj[i, j, 2] - h
            extent = 0.5 * length * abs(math.sin(dh)) + 0.5 * width * abs(math.cos(dh))
            out[i, j] = half_width[near] - abs(lateral) - extent
    return out


@njit(cache=True, nogil=True)
def nearest_distance_kernel(points: FloatArray, to: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """[P] distance (m) of each of points[P, 2] to the nearest of to[Q, 2] (inf when Q = 0)."""
    out = np.full(points.shape[0], np.inf)
    for i in range(points.shape[0]):
        best = np.inf
        for j in range(to.shape[0]):
            d2 = (points[i, 0] - to[j, 0]) ** 2 + (points[i, 1] - to[j, 1]) ** 2
            if d2 < best:
                best = d2
        out[i] = math.sqrt(best)
    return out


def load_kernels() -> None:
    """Compile (or load from the cache) every kernel now, on tiny inputs: `control.dwa.Dwa` calls it
    when it is made, so that no control step pays the compile (seconds, the first time)."""
    traj = np.zeros((1, 2, 3))
    footprint_clearance_kernel(traj, np.zeros((1, 5)), np.zeros(2), 1.0, 1.0)
    edge_clearance_kernel(traj, np.zeros((1, 2), dtype=np.intp), np.zeros((2, 3)), np.ones(2), 1.0, 1.0, 1)
    nearest_distance_kernel(np.zeros((1, 2)), np.zeros((1, 2)))
