"""The reference route as a polyline: projection of a point onto it (arc length s and signed
lateral offset d, left positive), and points, tangents and normals at arc lengths. Loops (the ends
within a segment of each other) wrap; open routes are extended straight beyond their ends.

The augmented memory's route window (`perception.memory.reference_window`) and the route-relative
candidate trajectories (`perception.candidates`) both stand on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Polyline:
    xy: FloatArray  # [K, 2], no zero-length segments
    cum: FloatArray  # [K] arc length at each point, m
    closed: bool  # a loop: arc length wraps with period cum[-1]
    seg: FloatArray  # [K - 1, 2] segment vectors
    len2: FloatArray  # [K - 1] squared segment lengths


_last_route: tuple[bytes, Polyline] | None = None  # the route changes rarely: keep the last one built


def polyline(route_xy: ArrayLike) -> Polyline:
    """The route prepared for projection and sampling (cached for the last route seen)."""
    global _last_route
    pts = np.ascontiguousarray(route_xy, dtype=float)
    key = repr(pts.shape).encode() + pts.tobytes()
    if _last_route is not None and _last_route[0] == key:
        return _last_route[1]
    line = _build(pts)
    _last_route = (key, line)
    return line


def check_route(route_xy: ArrayLike) -> None:
    """ValueError unless `route_xy` is a usable route ([K >= 2, 2] finite world-frame points)."""
    polyline(route_xy)


def _build(pts: FloatArray) -> Polyline:
    if pts.ndim != 2 or pts.shape[1] < 2 or len(pts) < 2:
        raise ValueError(f"a route is [K >= 2, 2] world-frame points, got shape {pts.shape}")
    pts = pts[:, :2]
    if not np.all(np.isfinite(pts)):
        raise ValueError("the route has non-finite points")
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate(([True], seg > 1e-9))
    pts = pts[keep]
    if len(pts) < 2:
        raise ValueError("the route has fewer than 2 distinct points")
    seg = np.hypot(*np.diff(pts, axis=0).T)
    gap = float(np.hypot(*(pts[-1] - pts[0])))
    closed = len(pts) > 3 and gap <= 1.5 * float(np.max(seg))
    if closed and gap > 1e-9:  # close the loop with its last segment
        pts = np.vstack((pts, pts[:1]))
        seg = np.append(seg, gap)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    vec = np.diff(pts, axis=0)
    return Polyline(pts, cum, closed, vec, np.einsum("ij,ij->i", vec, vec))


def project(line: Polyline, x: float, y: float) -> float:
    """Arc length of the point of the polyline nearest to (x, y)."""
    a, e = line.xy[:-1], line.seg
    t = np.clip(((x - a[:, 0]) * e[:, 0] + (y - a[:, 1]) * e[:, 1]) / line.len2, 0.0, 1.0)
    d2 = (a[:, 0] + t * e[:, 0] - x) ** 2 + (a[:, 1] + t * e[:, 1] - y) ** 2
    j = int(np.argmin(d2))
    return float(line.cum[j] + t[j] * (line.cum[j + 1] - line.cum[j]))


def sample(line: Polyline, s: FloatArray) -> FloatArray:
    """[n, 2] points at arc lengths s: wrapped on loops, extended along the end segments otherwise."""
    length = float(line.cum[-1])
    if line.closed:
        s = np.mod(s, length)
    sc = np.clip(s, 0.0, length)
    out = np.stack((np.interp(sc, line.cum, line.xy[:, 0]), np.interp(sc, line.cum, line.xy[:, 1])), axis=-1)
    if not line.closed:
        head = (line.xy[1] - line.xy[0]) / (line.cum[1] - line.cum[0])
        tail = (line.xy[-1] - line.xy[-2]) / (line.cum[-1] - line.cum[-2])
        before, after = np.minimum(s, 0.0), np.maximum(s - length, 0.0)
        out += before[:, None] * head + after[:, None] * tail
    return out


def tangent(line: Polyline, s: FloatArray) -> FloatArray:
    """[n] heading (rad) of the polyline's segment at each arc length (the end segments beyond the
    ends of an open route, wrapped on loops)."""
    length = float(line.cum[-1])
    sq = np.mod(s, length) if line.closed else np.clip(s, 0.0, length)
    j = np.clip(np.searchsorted(line.cum, sq, side="right") - 1, 0, len(line.seg) - 1)
    out: FloatArray = np.arctan2(line.seg[j, 1], line.seg[j, 0])
    return out


def frenet(line: Polyline, x: float, y: float) -> tuple[float, float]:
    """(s, d) of the point: arc length of its projection (m) and its signed lateral offset from
    the polyline (m, left of the direction of travel positive)."""
    s = project(line, x, y)
    p = sample(line, np.array([s]))[0]
    h = float(tangent(line, np.array([s]))[0])
    d = -(x - p[0]) * np.sin(h) + (y - p[1]) * np.cos(h)
    return s, float(d)


def frenet_to_world(line: Polyline, s: ArrayLike, d: ArrayLike) -> FloatArray:
    """[n, 3] (x, y, heading of the polyline there) of the points at arc lengths s, offset d (m,
    left positive) along the normal."""
    s_ = np.asarray(s, dtype=float).reshape(-1)
    d_ = np.broadcast_to(np.asarray(d, dtype=float), s_.shape)
    p = sample(line, s_)
    h = tangent(line, s_)
    out: FloatArray = np.stack((p[:, 0] - d_ * np.sin(h), p[:, 1] + d_ * np.cos(h), h), axis=-1)
    return out
