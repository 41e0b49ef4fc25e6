"""LVD-NMPC's cross-check of its free-distance head against the camera obstacle detector.

The network reads where each candidate offset runs into something (its free-distance head), and it
errs in a way of its own: at a bend's start it can read a box on the wrong side of the road (the
road beyond the bend runs behind the box, so the asphalt beside it looks like the way past). The
camera obstacle detector that DWA-NMPC plans with (`perception.obstacle_detector`, its tracks from
`perception.obstacle_tracker`) places a box by geometry (its ground contact back-projected) and errs
in other ways (a late grey car, a kerb pattern). The check measures, from the detector's tracks,
the free distance of each candidate offset with the same sweep as the head's labels
(`perception.free_space.free_along`), and LVD-NMPC drives on the shorter of the two for each
offset: where either sees something in the way, the speed cap brakes for it and the avoidance
steers off that offset. The candidates that run into a static track lose the score the teacher
charges a hit (`perception.free_space.collision_penalty`), so the ranking the network learnt
from that teacher is corrected where the detector sees what the network missed. The network still
ranks the candidates and sets the MPC's weights.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from control.policies.dwa_nmpc import CircleDetector, on_road_mask
from control.policies.interface import FloatArray, Image, RouteView, Sighting, VehicleState
from perception.candidates import Candidates
from perception.free_space import HIT_MARGIN, circle_spans, collision_penalty, edge_penalty, free_along
from perception.obstacle_tracker import ObstacleTracker, TrackerSettings
from perception.route_line import polyline
from vehicle.camera import CameraGeometry
from vehicle.params import VehicleParams

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class CheckSettings:
    # m added to a track's half width: the detector places a box's circle up to ~0.5 m off its
    # inner edge (p90, DWA-NMPC's obstacle_margin)
    margin: float = 0.0
    # m a track is continued along the route beyond the face the camera saw; None: one car length
    depth: float | None = None
    # m: a track centred this near the road's edge or beyond is the kerb's pattern (the detector's
    # steady false positives there), not a box on the road (DWA-NMPC's kerb_inset)
    kerb_inset: float = 0.25


@dataclass(frozen=True)
class Assessment:
    """What the detector's tracks say of one frame's candidates."""

    free: FloatArray  # [O] m per offset: how far the car can go on it (inf: nothing within range)
    penalty: FloatArray  # [K] score units each candidate loses for hitting a static track (0: clear)


class DetectorCheck:
    """The detector's tracks -> a free distance per candidate offset (see the module docstring)."""

    def __init__(
        self,
        params: VehicleParams,
        detector: CircleDetector,
        free_range: float,
        settings: CheckSettings | None = None,
        tracker_settings: TrackerSettings | None = None,
    ) -> None:
        """`free_range` (m): the head's range; the check reads no further (inf beyond, as the head)."""
        if not np.isfinite(free_range) or free_range <= 0.0:
            raise ValueError(f"the detector check needs a finite positive range, got {free_range}")
        self.params = params
        self.detector = detector
        self.free_range = free_range
        self.settings = settings or CheckSettings()
        # each box's filtered circle, not the union DWA-NMPC plans round: the union covers the metre
        # the circle wanders sideways as the view changes, which closes the way past on the box's
        # other side (a 1.8 m box read 3.2 m wide at a bend's start)
        tracking = tracker_settings or TrackerSettings(union=False)
        self.tracker = ObstacleTracker(CameraGeometry.for_vehicle(params), tracking)
        self._tracked = np.zeros((0, 5))
        self._standing: BoolArray = np.zeros(0, dtype=bool)
        self._tracked_stamp: float | None = None
        self._worker: ThreadPoolExecutor | None = None  # `detect_behind`'s thread, made at its first call
        self._pending: Future[Sighting] | None = None  # the last frame's detection, on that thread

    def reset(self) -> None:
        if self._pending is not None:
            wait([self._pending])  # the detector's state is then touched by this thread alone
            self._pending = None
        self.tracker.reset()
        self._tracked = np.zeros((0, 5))
        self._standing = np.zeros(0, dtype=bool)
        self._tracked_stamp = None

    def detect(self, image: Image, pose: tuple[float, float, float]) -> FloatArray:
        """The frame's obstacle circles [K, 3], map frame (what `PerceptionOutput.obstacles` carries)."""
        out: FloatArray = np.asarray(self.detector(image, pose), dtype=float).reshape(-1, 3)
        return out

    def detect_behind(self, image: Image, stamp: float, pose: tuple[float, float, float]) -> Sighting | None:
        """Starts `detect` on this frame (`image` seen at `stamp` s from `pose`) on the check's own
        thread and returns the last frame's, waiting for it where it is not finished (None: the
        first frame since the reset). Called after the network, the detection runs a frame behind,
        in the time to the next frame, instead of adding its ~4-6 ms to this frame's latency (or
        contending with the network for the GIL beside it); the tracker places each frame's circles
        at its own stamp and pose, and the tracks are carried to the control step's time. The
        thread is made at the first call, not in a process that may yet fork."""
        if self._worker is None:
            self._worker = ThreadPoolExecutor(1, thread_name_prefix="detector-check")
        previous = self._pending
        frame = np.array(image)  # the caller may reuse its buffer while the detector reads this copy
        self._pending = self._worker.submit(lambda: Sighting(stamp, pose, self.detect(frame, pose)))
        return None if previous is None else previous.result()

    def tracks(self, sighting: Sighting | None, state: VehicleState) -> tuple[FloatArray, BoolArray]:
        """The confirmed tracks [K, 5] (x, y, radius, vx, vy) at the state's time and [K] which of them
        stand (`ObstacleTracker.standing`), each sighting folded in once (None: none new)."""
        if sighting is not None and self._tracked_stamp != sighting.stamp:
            self._tracked = self.tracker.update(sighting.stamp, sighting.pose, sighting.circles)
            self._standing = self.tracker.standing()
            self._tracked_stamp = sighting.stamp
        out = self._tracked.copy()
        if self._tracked_stamp is not None:
            out[:, :2] += out[:, 3:5] * (state.stamp - self._tracked_stamp)
        return out, self._standing

    def assess(
        self,
        sighting: Sighting | None,
        state: VehicleState,
        route: RouteView,
        cand: Candidates,
        brake: float,
        sight: float,
    ) -> Assessment:
        """What the detector's tracks, with `sighting` folded in, say of the candidates `cand` (all of
        them, built at the state): each offset's free distance and each candidate's collision
        penalty (`Assessment`); `brake` (m/s^2) the planning deceleration of the stop after a
        candidate's horizon; `sight` (m): the tracks whose near end lies further beyond the car's
        front cost no candidate anything (the teacher's sight: `perception.train.candidate_scores`)."""
        tracks, standing = self.tracks(sighting, state)
        width = route.width_at if route.width is not None else None
        cfg = self.settings
        if width is not None and tracks.shape[0]:
            keep = on_road_mask(tracks, route.path, width, None, cfg.kerb_inset)
            tracks, standing = tracks[keep], standing[keep]
        depth = self.params.length if cfg.depth is None else cfg.depth
        line = polyline(route.xy)
        # what the check reads: the standing tracks and the moving ones (a lead car, its velocity
        # learnt); not a young or drifting one (a phantom, a circle sliding off a box close ahead)
        moving = np.hypot(tracks[:, 3], tracks[:, 4]) > 0.0
        trusted = standing | moving
        tracks, standing = tracks[trusted], standing[trusted]
        spans = circle_spans(tracks[:, :3], line, cand.s0, depth, cfg.margin)
        free = free_along(cand, spans, width, self.free_range, self.params)
        # the other cars move: they are the speed cap's (a lead car's gap), not a hit where they are
        # now (nor is a track the filter has not yet seen stand still: a lead car's, at first); and
        # as the teacher, only what lies within the candidates' sight of the car's front
        seen = cand.s0 + 0.5 * self.params.length + sight
        static = [sp for sp, keep in zip(spans, standing, strict=True) if keep and sp.s_lo <= seen]
        penalty = collision_penalty(cand, static, self.params, brake)
        if width is not None and penalty.any():
            # where the check overrules the network, not onto the road's edge: a footprint kept
            # within a hit margin of it (the +-2.5 m offsets of a 7 m road leave 8.5 cm) is a
            # tracking error from leaving the road; the stop is the better answer then
            penalty = penalty + edge_penalty(cand, width, self.params, HIT_MARGIN * self.params.width)
        return Assessment(np.where(free >= self.free_range, np.inf, free), penalty)


__all__ = ["Assessment", "CheckSettings", "CircleDetector", "DetectorCheck"]
