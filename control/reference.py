"""Reference paths and desired trajectories in the format the MPC tracks.

A desired trajectory is an array of shape (N, 3): the states (x, y, rho) wanted at times
t + dt, ..., t + N dt (m, m, rad), in the same world frame as the vehicle state.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class Path:
    """A polyline reference route parameterised by arc length (vectorized look-ups)."""

    def __init__(self, points: ArrayLike) -> None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            raise ValueError("a path needs at least two (x, y) points")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        keep = np.concatenate(([True], seg_len > 1e-9))
        pts = pts[keep]
        if pts.shape[0] < 2:
            raise ValueError("a path needs two distinct points")
        seg = np.diff(pts, axis=0)
        self.points: FloatArray = pts
        self.seg_len: FloatArray = np.hypot(seg[:, 0], seg[:, 1])
        self.s: FloatArray = np.concatenate(([0.0], np.cumsum(self.seg_len)))
        self.seg_heading: FloatArray = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        self.seg_dir: FloatArray = seg / self.seg_len[:, None]

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def project(self, xy: ArrayLike, hint: float | None = None, window: float = np.inf) -> FloatArray:
        """Arc length of the nearest path point to each of xy[..., 2].

        With `hint`, only segments within `window` of arc length around it are considered (for
        closed or self-approaching paths, pass the previous projection).
        """
        p = np.asarray(xy, dtype=float)
        lo, hi = 0, len(self.seg_len)
        if hint is not None:
            # the segments that reach into [hint - window, hint + window]: a contiguous run (s grows),
            # so only those are projected on (a long route's control step then costs no more)
            lo = int(np.searchsorted(self.s[1:], hint - window, side="left"))
            hi = int(np.searchsorted(self.s[:-1], hint + window, side="right"))
            if lo >= hi:  # none in the window: the first segment's foot point (what masking all gave)
                lo, hi = 0, 1
        pts, seg_dir, seg_len = self.points[lo:hi], self.seg_dir[lo:hi], self.seg_len[lo:hi]
        rel = p[..., None, :] - pts  # [..., M', 2]
        t = np.clip(np.einsum("...mi,mi->...m", rel, seg_dir), 0.0, seg_len)
        foot = pts + t[..., None] * seg_dir
        d2 = np.sum((p[..., None, :] - foot) ** 2, axis=-1)
        idx = np.argmin(d2, axis=-1)
        s: FloatArray = self.s[lo + idx] + np.take_along_axis(t, idx[..., None], axis=-1)[..., 0]
        return s

    def distance(self, xy: ArrayLike) -> FloatArray:
        """Distance of each of xy[..., 2] to the path."""
        p = np.asarray(xy, dtype=float)
        foot = self.sample(self.project(p))[..., :2]
        d: FloatArray = np.hypot(p[..., 0] - foot[..., 0], p[..., 1] - foot[..., 1])
        return d

    def sample(self, s: ArrayLike) -> FloatArray:
        """States (x, y, heading) at arc lengths s (clamped to the path; heading unwrapped)."""
        s_ = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        idx = np.clip(np.searchsorted(self.s, s_, side="right") - 1, 0, len(self.seg_len) - 1)
        t = s_ - self.s[idx]
        xy = self.points[idx] + t[..., None] * self.seg_dir[idx]
        out: FloatArray = np.concatenate((xy, self.seg_heading[idx][..., None]), axis=-1)
        return out

    def desired_trajectory(
        self,
        state: ArrayLike,
        speed: float,
        n: int,
        dt: float,
        hint: float | None = None,
        window: float = np.inf,
        cg_to_rear: float | None = None,
    ) -> FloatArray:
        """N desired states ahead of the vehicle's projection, spaced speed * dt along the path.

        The path's tangent is the direction of the centre-of-mass velocity, rho + omega. With
        `cg_to_rear` the desired heading is the body heading the kinematic bicycle has there,
        tangent - asin(l_r kappa) (kappa from the sampled points); without it, the tangent.
        Past the end of the path the trajectory stops at its last point (heading held).
        """
        z = np.asarray(state, dtype=float)
        s0 = float(self.project(z[:2], hint, window))
        s = s0 + speed * dt * np.arange(0, n + 2)
        traj = self.sample(s)
        if cg_to_rear is not None:
            # curvature from the tangent change between neighbouring samples (central difference)
            ds = np.maximum(np.gradient(s), 1e-9)
            kappa = np.gradient(np.unwrap(traj[:, 2])) / ds
            traj[:, 2] -= np.arcsin(np.clip(cg_to_rear * kappa, -1.0, 1.0))
        out = traj[1 : n + 1].copy()
        out[:, 2] = _align_heading(out[:, 2], float(z[2]))
        return out


def _align_heading(heading: FloatArray, reference: float) -> FloatArray:
    """Unwrap a heading sequence and shift it by 2 pi k so that its first value is near `reference`."""
    two_pi = 2.0 * np.pi
    h = heading
    if h.size > 1 and float(np.abs(np.diff(h)).max()) > np.pi:
        d = np.diff(h)
        d -= two_pi * np.round(d / two_pi)
        h = np.concatenate((h[:1], h[0] + np.cumsum(d)))
    out: FloatArray = h + two_pi * round((reference - float(h[0])) / two_pi)
    return out


def align_heading(heading: ArrayLike, reference: float) -> FloatArray:
    """Public form of the heading alignment used by the MPC and the reference builders."""
    return _align_heading(np.asarray(heading, dtype=float), reference)


def straight(length: float, start: tuple[float, float] = (0.0, 0.0), heading: float = 0.0, n: int = 50) -> Path:
    s = np.linspace(0.0, length, n)
    return Path(np.stack((start[0] + s * np.cos(heading), start[1] + s * np.sin(heading)), axis=-1))


def _count(length: float, n: int | None, spacing: float = 0.05) -> int:
    return n if n is not None else int(min(20000, max(50, np.ceil(length / spacing) + 1)))


def arc(radius: float, angle: float, left: bool = True, n: int | None = None) -> Path:
    """An arc starting at the origin heading +x, turning left (positive) or right."""
    n = _count(radius * angle, n)
    sign = 1.0 if left else -1.0
    phi = np.linspace(0.0, angle, n)
    x = radius * np.sin(phi)
    y = sign * radius * (1.0 - np.cos(phi))
    return Path(np.stack((x, y), axis=-1))


def sinusoid(length: float, amplitude: float, wavelength: float, n: int | None = None) -> Path:
    n = _count(length, n)
    x = np.linspace(0.0, length, n)
    return Path(np.stack((x, amplitude * np.sin(2.0 * np.pi * x / wavelength)), axis=-1))


def s_bend(radius: float, angle: float, n: int | None = None) -> Path:
    """A left arc followed by a right arc of the same radius and angle."""
    n = _count(radius * angle, n)
    first = arc(radius, angle, left=True, n=n).points
    phi = np.linspace(0.0, angle, n)[1:]
    # the second arc turns right, starting at the end of the first with heading `angle`
    cx = first[-1, 0] + radius * np.sin(angle)
    cy = first[-1, 1] - radius * np.cos(angle)
    x = cx - radius * np.sin(angle - phi)
    y = cy + radius * np.cos(angle - phi)
    return Path(np.concatenate((first, np.stack((x, y), axis=-1)), axis=0))


def circle(radius: float, left: bool = True, turns: float = 1.0, n: int | None = None) -> Path:
    return arc(radius, 2.0 * np.pi * turns, left=left, n=n)
