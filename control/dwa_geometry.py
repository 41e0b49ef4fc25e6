"""Geometry of the DWA planner (`control.dwa`): the footprint's clearance to obstacle circles, the
road frame of rollout points, the path re-routed round obstacle clusters (within the road), the
detour distance round circles, and the circles that cover a box. Numpy; the two clearance checks
of every rollout are compiled (`control.dwa_kernels`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.dwa_kernels import edge_clearance_kernel, footprint_clearance_kernel

FloatArray = NDArray[np.float64]


def detour_distance(points: FloatArray, goal: FloatArray, centres: FloatArray, radii: FloatArray) -> FloatArray:
    """Length of the shortest way from each of points[S, 2] to goal around each circle (summed
    detours, each circle taken on its own): tangent segments plus the arc where the straight line
    is blocked."""
    direct: FloatArray = np.hypot(points[:, 0] - goal[0], points[:, 1] - goal[1])
    if centres.shape[0] == 0:
        return direct
    total = direct.copy()
    for c, r in zip(centres, radii, strict=True):
        pc = points - c
        gc = goal - c
        d_p = np.hypot(pc[:, 0], pc[:, 1])
        d_g = float(np.hypot(gc[0], gc[1]))
        seg = goal - points
        seg_len2 = np.maximum((seg**2).sum(axis=1), 1e-12)
        t = np.clip(-(pc * seg).sum(axis=1) / seg_len2, 0.0, 1.0)
        closest = pc + t[:, None] * seg
        blocked = np.hypot(closest[:, 0], closest[:, 1]) < r
        d_p_c = np.maximum(d_p, r)
        d_g_c = max(d_g, r)
        tang = np.sqrt(d_p_c**2 - r**2) + np.sqrt(d_g_c**2 - r**2)
        cos_ang = np.clip((pc @ gc) / np.maximum(d_p * d_g, 1e-12), -1.0, 1.0)
        ang = np.arccos(cos_ang) - np.arccos(r / d_p_c) - np.arccos(r / d_g_c)
        around = tang + r * np.maximum(ang, 0.0)
        total += np.where(blocked, np.maximum(around - direct, 0.0), 0.0)
    return total


def _clusters(centres: FloatArray, radii: FloatArray) -> list[NDArray[np.intp]]:
    """Groups of circles that overlap (transitively): a detour goes round a group as a whole."""
    k = centres.shape[0]
    touch = np.hypot(*(centres[:, None, :] - centres[None, :, :]).transpose(2, 0, 1)) < radii[:, None] + radii[None, :]
    label = np.arange(k)
    for _ in range(k):  # label propagation: the smallest index in each connected group
        new = np.where(touch, label[None, :], k).min(axis=1)
        if np.array_equal(new, label):
            break
        label = new
    return [np.nonzero(label == g)[0] for g in np.unique(label)]


def _push_out(pts: FloatArray, normal: FloatArray, centres: FloatArray, radii: FloatArray, side: float) -> FloatArray:
    """Move each point along side * normal until it is outside every circle (onto a boundary)."""
    out = pts.copy()
    for _ in range(centres.shape[0]):  # each pass leaves every circle a point is in; it ends in a few
        d = out[:, None, :] - centres[None, :, :]  # [M, K, 2]
        dn = (d * normal[:, None, :]).sum(axis=2)
        d2 = (d * d).sum(axis=2)
        inside = d2 < radii * radii - 1e-12
        if not np.any(inside):
            break
        # the exit point along side * normal: |d + t n| = r with t of the sign of side; the farthest one
        t = side * (-side * dn + np.sqrt(np.maximum(radii * radii - d2 + dn * dn, 0.0)))
        step = np.where(inside, side * t, 0.0).max(axis=1)
        out += (side * step)[:, None] * normal
    return out


def reroute(
    pts: FloatArray,
    heading: FloatArray,
    vehicle: FloatArray,
    centres: FloatArray,
    collide: FloatArray,
    keep_out: FloatArray,
    lateral_limit: FloatArray | None = None,
) -> FloatArray:
    """The path points pts[M, 2] (tangent heading[M]) re-routed round the obstacle clusters they cross.

    collide: the collision radius of each obstacle (centre to the vehicle's centre), keep_out: the
    radius the re-routed path keeps (m); lateral_limit[M]: how far the vehicle's centre may leave
    each point sideways and stay on the road (m; None: no edges). A side whose detour would leave
    the road counts those points as blocked, so the other side is taken where it is free.
    """
    normal = np.stack((-np.sin(heading), np.cos(heading)), axis=1)
    out = pts.copy()
    for group in _clusters(centres, keep_out):
        c, r = centres[group], keep_out[group]
        d2 = ((out[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        hit = np.nonzero((d2 < r * r).any(axis=1))[0]
        if hit.size == 0:
            continue
        # the side the vehicle is on, relative to the group at the nearest blocked point, first; the
        # other side where that one is blocked (an obstacle near the edge on the vehicle's side)
        i0 = hit[np.argmin(((out[hit] - vehicle) ** 2).sum(axis=1))]
        offset = float(normal[i0] @ (vehicle - c.mean(axis=0)))
        first = -1.0 if offset < -1e-3 else 1.0
        best: FloatArray | None = None
        best_blocked = np.inf
        for side in (first, -first):
            if best_blocked == 0:
                break
            cand = _push_out(out[hit], normal[hit], c, r, side)
            gap = np.hypot(cand[:, None, 0] - centres[:, 0], cand[:, None, 1] - centres[:, 1]) - collide
            bad = gap.min(axis=1) <= 0.0
            if lateral_limit is not None:
                bad |= np.abs(((cand - pts[hit]) * normal[hit]).sum(axis=1)) > lateral_limit[hit]
            n_blocked = int(np.count_nonzero(bad))
            if n_blocked < best_blocked:  # ties keep the first: the vehicle's side (left dead centre)
                best, best_blocked = cand, n_blocked
        assert best is not None
        out[hit] = best
    return out


def smooth_offsets(s: FloatArray, offset: FloatArray, slope: float) -> FloatArray:
    """The lateral offsets offset[M] (at arc lengths s[M], m) with ramps of at most `slope` (m per m)
    into and out of each detour: per side, the upper envelope of the pushed points' offsets minus
    slope * |ds|, so the path turns away early instead of at the obstacle's edge."""
    out = np.zeros_like(offset)
    for sign in (1.0, -1.0):
        side = np.maximum(sign * offset, 0.0)
        idx = np.nonzero(side > 1e-9)[0]
        if idx.size:
            env = (side[idx][None, :] - slope * np.abs(s[:, None] - s[idx][None, :])).max(axis=1)
            out += sign * np.maximum(env, 0.0)
    return out


def footprint_clearance(traj: FloatArray, obs: FloatArray, t: FloatArray, length: float, width: float) -> FloatArray:
    """[S, T] distance (m, negative: overlap) of a length x width rectangle centred on each state of
    traj[S, T, 3] to the nearest circle obs[K, 5] (x, y, radius, vx, vy), each circle moved at its
    constant velocity to the state's time t[T] (s from now). Compiled: `control.dwa_kernels`."""
    return footprint_clearance_kernel(
        np.ascontiguousarray(traj, dtype=float),
        np.ascontiguousarray(obs, dtype=float).reshape(-1, 5),
        np.ascontiguousarray(t, dtype=float),
        float(length),
        float(width),
    )


def edge_clearance(
    traj: FloatArray,
    guess: NDArray[np.intp],
    ref: FloatArray,
    half_width: FloatArray,
    length: float,
    width: float,
    search: int,
) -> FloatArray:
    """[S, T] distance (m, negative: beyond) of the rectangle on each state of traj[S, T, 3] to the
    nearer road edge. ref[M, 3]: the centreline sampled evenly (x, y, heading), half_width[M] there;
    guess[S, T]: the index of ref near each state (the distance driven), searched +-`search`.
    Compiled: `control.dwa_kernels`."""
    return edge_clearance_kernel(
        np.ascontiguousarray(traj, dtype=float),
        np.ascontiguousarray(guess, dtype=np.intp),
        np.ascontiguousarray(ref, dtype=float),
        np.ascontiguousarray(half_width, dtype=float),
        float(length),
        float(width),
        int(search),
    )


def box_obstacle(centre: ArrayLike, length: float, width: float, heading: float = 0.0) -> FloatArray:
    """Circles [K, 3] (x, y, radius) that cover a length x width box (m) centred at `centre`, its
    length along `heading` (rad): equal circles at most half the short side apart along the long
    axis, each reaching the corners of its slice (they stick out at most 6 % of the short side)."""
    if length <= 0 or width <= 0:
        raise ValueError("a box needs a positive length and width")
    c = np.asarray(centre, dtype=float).reshape(2)
    long_, short = (length, width) if length >= width else (width, length)
    axis = heading if length >= width else heading + 0.5 * np.pi
    n = max(1, int(np.ceil(long_ / (0.5 * short))))
    pitch = long_ / n
    t = (np.arange(n) + 0.5) * pitch - 0.5 * long_
    radius = float(np.hypot(0.5 * short, 0.5 * pitch))
    out = np.empty((n, 3))
    out[:, 0] = c[0] + t * np.cos(axis)
    out[:, 1] = c[1] + t * np.sin(axis)
    out[:, 2] = radius
    return out
