"""Tracked obstacles from per-frame detections: what DWA-NMPC plans round instead of raw detections.

The camera detector (`perception.obstacle_detector`) gives circles per frame, with false positives
(about 0.14 a frame) and misses. A track is a circle with a constant-velocity state, updated by an
alpha-beta filter from the detections associated with it (greedy nearest neighbour within a gate
that grows with range, as the detector's range error does). A track is used (confirmed) after
`confirm_hits` detections within its first `confirm_window` frames, so a one-frame phantom never
reaches the planner. It is dropped after `max_misses` frames in a row unseen while the camera should
see it (a static track seen `established_hits` times is exempt: the detector misses a box for
seconds at a time, 2 s on a wall 40 m ahead on arc-right-r300/1777002), or `out_of_view_s` after it
was last seen (an obstacle the vehicle passes leaves the view beside it: it is kept while the
vehicle goes by). An established static track last seen within `keep_near` of the camera and still
that near, straight ahead (within `keep_lateral` to either side), is kept however long unseen: the
detector loses a box that fills the bottom of the frame, and a car standing before a wall it has
seen must not forget the wall and drive on (sinusoid/2000005, 2000007).

Its velocity is reported only once it is clearly moving (`moving_speed`), has a history
(`velocity_hits`) and has gone `moving_distance` from where it was first seen, and is learnt within
`velocity_range` only: a far wall's range errs by metres (163 -> 171 m in 0.4 s, same trial), and
the detected near face of a static box shifts as the view angle changes (by up to the box's depth as
the vehicle closes in); neither must read as motion.

A detection whose near face lies within `clip_margin` of the image's bottom or sides is of a box the
frame cuts off (its seen width and range are wrong, the circle slides away from the box as the
vehicle comes close): it keeps its track alive but neither moves it nor starts a new one. A static
track is reported as the union of its whole detections across the line of sight (the circle whose
diameter covers their sideways extents, at most `max_union_radius`; along the line of sight it
follows the filter, as the range errs there): the detector's circle on a box's near face errs by up
to a metre sideways as the view changes, and what was seen of the box from afar stays covered as the
vehicle closes in.

Pure computation: `update(stamp, pose, circles)` once per camera frame, in frame order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from vehicle.camera import CameraGeometry

FloatArray = NDArray[np.float64]


class TrackerSettings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    gate: float = Field(default=1.5, gt=0, description="association distance at zero range, m")
    gate_per_m: float = Field(default=0.04, ge=0, description="added to the gate per metre of range, m/m")
    confirm_hits: int = Field(default=3, ge=1, description="detections before a track is used")
    confirm_window: int = Field(default=5, ge=1, description="frames a new track has to gather them")
    max_misses: int = Field(default=8, ge=1, description="frames in a row unseen in view before a drop")
    established_hits: int = Field(
        default=8, ge=1, description="a static track seen this often is dropped only after out_of_view_s"
    )
    out_of_view_s: float = Field(default=4.0, gt=0, description="kept this long unseen out of the view, s")
    alpha: float = Field(default=0.5, gt=0, le=1, description="position gain of the filter")
    beta: float = Field(default=0.15, ge=0, le=2, description="velocity gain of the filter")
    radius_gain: float = Field(default=0.3, gt=0, le=1, description="smoothing of the radius")
    moving_speed: float = Field(default=2.0, ge=0, description="slower than this a track is static, m/s")
    velocity_hits: int = Field(default=6, ge=2, description="detections before a velocity is reported")
    velocity_range: float = Field(
        default=40.0, gt=0, description="velocity learnt only nearer than this (the range errs farther), m"
    )
    moving_distance: float = Field(default=5.0, ge=0, description="gone from its first place to move, m")
    max_speed: float = Field(default=40.0, gt=0, description="velocity estimates clipped to this, m/s")
    view_margin: float = Field(default=0.05, ge=0, description="image border left out of the view, fraction")
    max_range: float = Field(default=0.0, ge=0, description="view range, m; 0: 90 camera heights (the detector's)")
    max_union_radius: float = Field(default=2.0, gt=0, description="a static track's union at most, m")
    clip_margin: float = Field(default=0.08, ge=0, lt=0.5, description="border of a cut-off box, image fraction")
    keep_near: float = Field(
        default=12.0, ge=0, description="an established static track seen and still this near (m) is kept unseen"
    )
    keep_lateral: float = Field(default=2.5, ge=0, description="... if at most this far to either side, m")
    settle_frames: int = Field(
        default=10,
        ge=1,
        description="frames a track must have stayed within moving_distance of where it was first seen "
        "to count as standing (`standing`: a lead car the filter has not yet seen move is not one)",
    )
    stand_range: float = Field(
        default=12.0,
        ge=0,
        description="a track first seen nearer than this (m) never stands: the detector's circles on a box "
        "that fills the frame's bottom slide and split into tracks of their own",
    )
    union: bool = Field(
        default=True,
        description="a static track reported as the union of its detections (DWA-NMPC's circles); false: "
        "its filtered circle (LVD-NMPC's detector check, which needs the box's side, not its cover)",
    )


@dataclass
class Track:
    x: float  # m, map frame
    y: float
    r: float  # m
    vx: float = 0.0  # m/s
    vy: float = 0.0
    stamp: float = 0.0  # s, time of the state
    last_seen: float = 0.0  # s
    last_range: float = math.inf  # m from the camera when last seen
    hits: int = 1
    age: int = 1  # frames since it was started
    misses: int = 0  # frames in a row unseen while in view
    confirmed: bool = False  # enough detections: the planner sees it
    x0: float = math.nan  # m, where it was first seen (nan: x, y at creation)
    y0: float = math.nan
    ux: float = math.nan  # m, the union of its whole detections (nan: the first circle)
    uy: float = math.nan
    ur: float = math.nan
    first_range: float = math.inf  # m from the camera where it was first seen

    def __post_init__(self) -> None:
        if math.isnan(self.x0):
            self.x0, self.y0 = self.x, self.y
        if math.isnan(self.ur):
            self.ux, self.uy, self.ur = self.x, self.y, self.r


class ObstacleTracker:
    """Confirmed, constant-velocity tracks of the detector's circles; see the module docstring."""

    def __init__(self, camera: CameraGeometry, settings: TrackerSettings | None = None) -> None:
        self.camera = camera
        self.settings = s = settings or TrackerSettings()
        self.max_range = s.max_range if s.max_range > 0 else 90.0 * camera.mount.height
        self.tracks: list[Track] = []

    def reset(self) -> None:
        self.tracks.clear()

    def in_view(
        self, xy: FloatArray, pose: tuple[float, float, float], margin: float | None = None, bottom: float = 0.0
    ) -> NDArray[np.bool_]:
        """Which ground points [K, 2] (map frame) the camera at `pose` sees within its range, at
        least `margin` (default `view_margin`) of the width from the sides, `bottom` of the height
        from the bottom (image fractions)."""
        k = self.camera.intrinsics
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        pix, depth = self.camera.project(pts, pose)
        m = self.settings.view_margin if margin is None else margin
        veh = self.camera.world_to_vehicle(pts, pose)
        rng = np.hypot(veh[:, 0] - self.camera.mount.forward, veh[:, 1])
        with np.errstate(invalid="ignore"):
            inside = (
                (depth > 0)
                & (pix[:, 0] >= m * k.width)
                & (pix[:, 0] <= (1 - m) * k.width)
                & (pix[:, 1] <= (1.0 - bottom) * k.height)
                & (rng <= self.max_range)
            )
        out: NDArray[np.bool_] = inside
        return out

    def update(self, stamp: float, pose: tuple[float, float, float], circles: FloatArray) -> FloatArray:
        """Fold one frame's circles [K, 3] (x, y, radius; map frame) in; the confirmed tracks."""
        s = self.settings
        det = np.asarray(circles, dtype=float).reshape(-1, 3)
        for tr in self.tracks:  # predict to the frame (a static one stays put)
            if self._moving(tr):
                tr.x += tr.vx * (stamp - tr.stamp)
                tr.y += tr.vy * (stamp - tr.stamp)
            tr.stamp = stamp
        used = np.zeros(det.shape[0], dtype=bool)
        whole = self._whole(det, pose)
        matched: set[int] = set()
        if self.tracks and det.shape[0]:
            tx = np.array([[t.x, t.y] for t in self.tracks])
            d = np.hypot(tx[:, None, 0] - det[None, :, 0], tx[:, None, 1] - det[None, :, 1])
            rng = np.hypot(det[:, 0] - pose[0], det[:, 1] - pose[1])
            gate = s.gate + s.gate_per_m * rng + det[:, 2]
            for flat in np.argsort(d, axis=None):
                i, j = divmod(int(flat), det.shape[0])
                if d[i, j] > gate[j]:
                    break
                if i in matched or used[j]:
                    continue
                matched.add(i)
                used[j] = True
                self._correct(self.tracks[i], det[j], stamp, move=bool(whole[j]), eye=self._eye(pose))
        xy = np.array([[t.x, t.y] for t in self.tracks]).reshape(-1, 2)
        visible = self.in_view(xy, pose)
        veh = self.camera.world_to_vehicle(xy, pose)
        # straight ahead and near: where a box the car stands before fills the frame's bottom
        in_front = (veh[:, 0] > 0.0) & (np.abs(veh[:, 1]) < s.keep_lateral)
        near = np.hypot(veh[:, 0] - self.camera.mount.forward, veh[:, 1]) < s.keep_near
        kept: list[Track] = []
        for i, tr in enumerate(self.tracks):
            if i not in matched:
                tr.misses = tr.misses + 1 if visible[i] else tr.misses
                tr.age += 1
            if not tr.confirmed and tr.age >= s.confirm_window and tr.hits < s.confirm_hits:
                continue  # a phantom: too few detections in its first frames
            established = tr.hits >= s.established_hits and not self._moving(tr)
            if tr.misses > (s.max_misses if tr.confirmed else 1) and not established:
                continue
            # unseen for out_of_view_s: dropped, unless it is a static box the detector saw up close and
            # lost as it came to fill the frame's bottom, still near and straight ahead
            hidden = bool(in_front[i] and near[i]) and tr.last_range < s.keep_near
            if stamp - tr.last_seen > s.out_of_view_s and not (established and hidden):
                continue
            kept.append(tr)
        for j in np.nonzero(~used & whole)[0].tolist():  # a cut-off box's circle starts no track
            x, y, r = det[j]
            born = float(np.hypot(*(det[j, :2] - self._eye(pose))))
            kept.append(Track(float(x), float(y), float(r), stamp=stamp, last_seen=stamp, first_range=born))
        self.tracks = kept
        return self.confirmed(stamp)

    def _whole(self, det: FloatArray, pose: tuple[float, float, float]) -> NDArray[np.bool_]:
        """Which detections [K, 3] show a whole box: their near face (one radius from the centre
        towards the camera) is clear of the image's bottom and sides by `clip_margin`."""
        if det.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        eye = self._eye(pose)
        ray = det[:, :2] - eye
        dist = np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-6)
        face = det[:, :2] - (det[:, 2] / dist)[:, None] * ray
        m = self.settings.clip_margin
        return self.in_view(face, pose, margin=m, bottom=m)

    def _eye(self, pose: tuple[float, float, float]) -> FloatArray:
        """The camera's ground position (map frame, m)."""
        f = self.camera.mount.forward
        return np.array([pose[0] + f * math.cos(pose[2]), pose[1] + f * math.sin(pose[2])])

    def _correct(
        self, tr: Track, z: FloatArray, stamp: float, move: bool = True, eye: FloatArray | None = None
    ) -> None:
        s = self.settings
        if move:
            dt = max(stamp - tr.last_seen, 1e-3)
            ex, ey = float(z[0]) - tr.x, float(z[1]) - tr.y
            tr.x += s.alpha * ex
            tr.y += s.alpha * ey
            if eye is None or math.hypot(float(z[0]) - eye[0], float(z[1]) - eye[1]) <= s.velocity_range:
                tr.vx += s.beta * ex / dt
                tr.vy += s.beta * ey / dt
            speed = math.hypot(tr.vx, tr.vy)
            if speed > s.max_speed:
                tr.vx, tr.vy = tr.vx * s.max_speed / speed, tr.vy * s.max_speed / speed
            tr.r += s.radius_gain * (float(z[2]) - tr.r)
            union = _union_across((tr.ux, tr.uy, tr.ur), z, eye if eye is not None else z[:2], s.alpha)
            # too wide to be one box's error: the latest circle
            tr.ux, tr.uy, tr.ur = union if union[2] <= s.max_union_radius else (float(z[0]), float(z[1]), float(z[2]))
        tr.hits += 1
        tr.age += 1
        tr.misses = 0
        tr.last_seen = stamp
        if eye is not None:
            tr.last_range = math.hypot(float(z[0]) - eye[0], float(z[1]) - eye[1])
        if tr.hits >= s.confirm_hits:
            tr.confirmed = True

    def _moving(self, tr: Track) -> bool:
        s = self.settings
        return (
            tr.hits >= s.velocity_hits
            and math.hypot(tr.vx, tr.vy) >= s.moving_speed
            and math.hypot(tr.x - tr.x0, tr.y - tr.y0) >= s.moving_distance
        )

    def standing(self) -> NDArray[np.bool_]:
        """[M] for each confirmed track (`confirmed`'s rows): whether it stands, i.e. is not moving,
        was first seen at least `stand_range` away, has been tracked `settle_frames` frames and is
        still within `moving_distance` of where it was first seen. A lead car whose velocity the
        filter has not learnt yet does not stand."""
        s = self.settings
        out = [
            not self._moving(tr)
            and tr.age >= s.settle_frames
            and tr.first_range >= s.stand_range
            and math.hypot(tr.x - tr.x0, tr.y - tr.y0) < s.moving_distance
            for tr in self.tracks
            if tr.confirmed
        ]
        return np.array(out, dtype=bool)

    def confirmed(self, stamp: float) -> FloatArray:
        """[M, 5] (x, y, radius, vx, vy) of the confirmed tracks at `stamp` (constant velocity
        from their last state; a track not clearly moving is its union circle, or its filtered one
        without `union`, zero velocity)."""
        rows = []
        for tr in self.tracks:
            if not tr.confirmed:
                continue
            if self._moving(tr):
                dt = stamp - tr.stamp
                rows.append((tr.x + tr.vx * dt, tr.y + tr.vy * dt, tr.r, tr.vx, tr.vy))
            elif self.settings.union:
                rows.append((tr.ux, tr.uy, tr.ur, 0.0, 0.0))
            else:
                rows.append((tr.x, tr.y, tr.r, 0.0, 0.0))
        return np.array(rows, dtype=float).reshape(-1, 5)


def _union_across(
    u: tuple[float, float, float], z: FloatArray, eye: FloatArray, alpha: float
) -> tuple[float, float, float]:
    """The union circle u (x, y, r) grown by the detection z (x, y, r) across the line of sight from
    `eye` (the circle on the hull of both sideways extents) and moved `alpha` of the way along it."""
    ray = np.asarray(z[:2], dtype=float) - eye
    n = float(np.hypot(ray[0], ray[1]))
    along = ray / n if n > 1e-6 else np.array([1.0, 0.0])
    across = np.array([-along[1], along[0]])
    e = np.asarray(z[:2], dtype=float) - np.array(u[:2])
    ea, ec = float(e @ along), float(e @ across)
    lo, hi = min(-u[2], ec - float(z[2])), max(u[2], ec + float(z[2]))
    mid = 0.5 * (lo + hi)
    x = u[0] + alpha * ea * along[0] + mid * across[0]
    y = u[1] + alpha * ea * along[1] + mid * across[1]
    return float(x), float(y), 0.5 * (hi - lo)
