"""LVD-NMPC: the vision dynamics network sets the desired path and the MPC weights.

Two ways to set the path, chosen by the weight file (`route_candidates` in its metadata):
- candidates (the paper's "the vehicle selects the best desired trajectory from the set of
  possible candidates"): the route-relative candidates of `perception.candidates` built from the
  car's pose and speed, the network's scores of them (its Q(s, z_d)) choosing one with hysteresis
  (`candidate_choice`); where w (the traversable width) falls below `STOP_WIDTH` the way is closed
  and the chosen offset's stop is driven. A stop the scores chose with the way open is driven until
  the car stands; then, while the free-distance head sees room beyond the standoff (`CREEP_CAP`),
  the car creeps on at that offset's lowest moving level, capped by the head. The speed cap reads
  the head through `FreeMemory`: a box it loses for a few frames still counts where it was seen
  (less the distance driven since); the swap to a free offset reads the head now. A lateral move keeps
  its start while its target holds (`perception.candidates.manoeuvre`): rebuilt from the car every
  tick, its ramp would start flat again and again and the car would drift towards the target far
  slower than the move planned;
- curvature: z_d = z_ref + z_c from the network's c (the weights trained before the candidates).
Both track with Q = diag(w), R = diag(1 - w).

With a detector check (`detector_check`, `models.lvd_detector_check`) the camera obstacle detector
runs on each frame on a thread of its own after the network, in the time to the next frame (its
circles read a frame later, `DetectorCheck.detect_behind`): each offset's free distance is the
shorter of the head's and the check's, and the candidates that run into a standing track lose the
score the teacher charges a hit before the scores choose."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from control.mpc.settings import MpcSettings
from control.policies.candidate_choice import CandidateChooser, ChoiceSettings
from control.policies.detector_check import Assessment, DetectorCheck
from control.policies.free_memory import FreeMemory
from control.policies.interface import (
    CandidateDrive,
    ControlOutput,
    FloatArray,
    Image,
    PerceptionOutput,
    RouteView,
    VehicleState,
    lagged_command,
    max_curvature,
    speed_profile,
    stop_output,
)
from control.policies.tracking import MpcTracker
from control.reference import align_heading
from perception.candidates import (
    CandidateSettings,
    allowed_speed,
    build_candidates,
    candidate_grid,
    free_speed_cap,
    manoeuvre,
    sight_of,
)
from perception.frames import dct_scale
from perception.geometry import vision_dynamics_term
from perception.route_line import polyline
from vehicle.camera import CameraGeometry
from vehicle.params import VehicleParams

STOP_WIDTH = 0.1  # w below this: no corridor admits the car (its label is 0 there), drive the stop
# m/s: standing on a stop the scores ranked first (the way open by w) where the head's cap on that
# offset still allows this much, the car creeps on at the lowest moving level until the cap falls
# below it (a network that ranks the stop first 25 m before a wall would stand there for good)
CREEP_CAP = 1.0
STANDING = 0.3  # m/s: below this the car stands (a creep may start)
JUMP_DISTANCE = 20.0  # m from the route: further, the pose jumped (a road is < 10 m wide) and is searched afresh


class LvdNmpcPolicy:
    """LVD-NMPC: the vision dynamics network gives (c, w); they give the desired trajectory z_d,
    the weights Q = diag(w), R = diag(1 - w) and the correction h; the sequentially linearized MPC
    tracks it.

    z_d = z_ref + z_c (the paper's equation): z_ref is the route ahead of the vehicle's projection
    at the planned speeds (w v_max, reached at the preset's acceleration); z_c is the vision's
    deviation from it, in the vehicle frame: the arc of the vision curvature c minus the arc of the
    route's own curvature over the horizon, both travelled at those speeds from the vehicle's pose.
    Where the vision agrees with the route, z_d is the route, so a drift off the centreline is
    corrected (a bare arc from the pose never comes back); in front of an obstacle the vision's
    curvature departs from the route's and z_d bends away by the difference.

    `frame_period`: the network's memory was trained on frames this far apart (the weight file's
    `camera_hz`); a faster camera's frames in between are skipped (`PerceptionOutput.fresh`).
    `input_size`: the network's (width, height); given, JPEG frames are decoded at the DCT scale
    that leaves it (`perception.frames.dct_scale`), else at full size."""

    name: ClassVar[str] = "lvd-nmpc"

    def __init__(
        self,
        params: VehicleParams,
        perception: LvdPerceptionLike,
        mpc_settings: MpcSettings | None = None,
        *,
        h_gains: tuple[float, float, float] = (0.0, 0.0, 0.0),
        frame_period: float | None = None,
        input_size: tuple[int, int] | None = None,
        candidates: CandidateSettings | None = None,
        choice: ChoiceSettings | None = None,
        check: DetectorCheck | None = None,
    ) -> None:
        self.params = params
        # None: the head's free distances alone; else each offset's is the shorter of the head's and
        # the camera obstacle detector's (`detector_check`)
        self.check = check
        self._checked: tuple[float, Assessment] | None = None  # (frame stamp, the check's assessment there)
        # None: the curvature path; else the route-relative candidates the network scores
        self.candidates = candidates
        self.camera = CameraGeometry.for_vehicle(params)
        self.chooser: CandidateChooser | None = None
        if candidates is not None:
            self._grid = candidate_grid(candidates)  # [K] offsets (m), [K] speed levels
            self.chooser = CandidateChooser(self._grid[0], choice)
            self._creep_to = _lowest_moving(*self._grid)  # [K]: each candidate's offset at its creep level
        self.chosen: int | None = None  # the candidate driven at the last step
        # (start s m, start offset m, target offset m, length m) of the lateral move being driven
        self._anchor: tuple[float, float, float, float] | None = None
        self.perception = perception
        self.input_size = input_size
        self.tracker = MpcTracker(params, mpc_settings or MpcSettings())
        self.h_gains = h_gains  # (k_x, k_y, k_rho) of the vision dynamics term; 0: the nominal model alone
        self.frame_period = frame_period  # s between the frames the network sees; None: every frame
        self._speed_cmd: float | None = None  # the last commanded speed, m/s
        self._last: PerceptionOutput | None = None  # the last fresh vision output
        self._hint: float | None = None  # arc length of the vehicle's last projection on the route, m
        self._route: RouteView | None = None  # the route the hint and the anchor are on
        self._allowed: tuple[float, float] | None = None  # (frame stamp, the candidates' level 1 there, m/s)
        self._drive: CandidateDrive | None = None  # this step's choice, for the log (ControlOutput.candidate)
        self._creeping = False  # on from a standstill on a stop with room ahead (CREEP_CAP), until the room ends
        self.free_memory = FreeMemory()  # the speed cap's free distances: the head's misses filled from its last second

    @property
    def last_drive(self) -> CandidateDrive | None:
        """The last control step's choice among the candidates (its `ControlOutput.candidate`: the
        index driven and what the candidates were built from); None: none chosen at that step."""
        return self._drive

    def reset(self) -> None:
        self.perception.reset()
        self.tracker.reset()
        self._speed_cmd = None
        self._last = None
        self._hint = None
        self._route = None
        self._allowed = None
        self._drive = None
        self.chosen = None
        self._anchor = None
        self._creeping = False
        self.free_memory.reset()
        self._checked = None
        if self.check is not None:
            self.check.reset()
        if self.chooser is not None:
            self.chooser.reset()

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        last = self._last
        # 0.75: a frame a little early (camera jitter) still counts as the next one
        period = self.frame_period
        if last is not None and period is not None and 0.0 <= frame_stamp - last.frame_stamp < 0.75 * period:
            return PerceptionOutput(
                last.frame_stamp,
                last.c,
                last.w,
                0.0,
                obstacles=last.obstacles,
                sighting=last.sighting,
                fresh=False,
                scores=last.scores,
                free=last.free,
            )
        return None

    def decode_scale(self, width: int, height: int) -> int:
        return 1 if self.input_size is None else dct_scale(width, height, *self.input_size)

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        t0 = time.perf_counter()
        skipped = self.skip(frame_stamp)
        if skipped is not None:
            return skipped
        out = self.perception.on_frame(image, frame_stamp, _memory_state(state), route.xy)
        # after the network: the detection then runs in the time to the next frame, not beside it
        sighting = None if self.check is None else self.check.detect_behind(image, frame_stamp, state.pose)
        self._last = PerceptionOutput(
            frame_stamp,
            float(out.c),
            float(out.w),
            time.perf_counter() - t0,
            obstacles=np.zeros((0, 3)) if sighting is None else sighting.circles,
            scores=out.scores,
            free=out.free,
            sighting=sighting,
        )
        return self._last

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        t0 = time.perf_counter()
        self._drive = None
        state = self.tracker.smoothed(state)
        if route is not self._route:  # a new route: its projection and the move are searched afresh
            self._route, self._hint, self._anchor = route, None, None
        if perception is None:
            return stop_output(state, perception, t0, "no vision output yet")
        if not (math.isfinite(perception.c) and math.isfinite(perception.w)):
            return stop_output(state, perception, t0, "non-finite vision output")
        p, ms = self.params, self.tracker.settings
        c = min(max_curvature(p), max(-max_curvature(p), perception.c))  # what the steering can do
        w = min(1.0, max(0.0, perception.w))
        # the profile starts at the speed last commanded: the powertrain lags (0.6 s on the passenger
        # car), so starting it at the measured speed would ask for almost no acceleration
        v0 = lagged_command(self._speed_cmd, state.speed, p)
        if self.candidates is not None:
            if perception.scores is None or not bool(np.all(np.isfinite(perception.scores))):
                return stop_output(state, perception, t0, "no finite candidate scores")
            desired = self._chosen_path(state, route, perception, w, v0)
        else:
            speeds = speed_profile(v0, w * p.max_speed, ms.horizon_steps, ms.dt, p)
            desired = self._desired(state, route, c, speeds, ms.dt)
        k_x, k_y, k_rho = self.h_gains
        h = vision_dynamics_term(c, w, k_x, k_y, k_rho)
        out = self.tracker.track(state, perception, desired, perception.c, w, h, t0)
        if self._drive is not None:  # six numbers: the log's writer thread draws the candidates from them
            out = dataclasses.replace(out, candidate=self._drive)
        self._speed_cmd = out.speed if math.isfinite(out.speed) else None
        return out

    def _chosen_path(
        self, state: VehicleState, route: RouteView, perception: PerceptionOutput, w: float, v0: float
    ) -> FloatArray:
        """z_d: the candidate the scores choose (its stop where w says the way is closed), [N, 3] map frame."""
        cfg, chooser, p = self.candidates, self.chooser, self.params
        assert cfg is not None and chooser is not None and perception.scores is not None
        s0 = self._project(state, route)
        if self._allowed is None or self._allowed[0] != perception.frame_stamp:
            # level 1 of the candidates the frame's scores are for: once a frame, not a tick
            reach = p.max_speed**2 / (2.0 * cfg.brake_fraction * p.max_decel)  # m: braking from top speed
            limit = route.lowest_speed_limit(s0, s0 + reach)
            self._allowed = (
                perception.frame_stamp,
                allowed_speed(route.xy, state.pose, state.speed, limit, p, cfg, self.camera),
            )
        top = self._allowed[1]
        scores, checked = self._checked_scores(state, route, perception, v0, top)
        k = chooser.choose(scores)
        offsets, levels = self._grid
        if w < STOP_WIDTH:  # that offset's stop
            k = int(np.argmin(np.abs(offsets - offsets[k]) + 10.0 * levels))
        driven = cfg
        if perception.free is not None:  # a stop short of what the chosen offset runs into; car following
            # the head's free distances, or where the detector check is on, the shorter of its and the check's
            seen = perception.free if checked is None else np.minimum(perception.free, checked)
            # the cap brakes for what the head saw and has lost since (FreeMemory)
            free = self.free_memory.update(perception.frame_stamp, s0, seen, _lateral(route, s0, state))
            limits = [free_speed_cap(float(f), v0, p, cfg) for f in free]  # per offset
            if w >= STOP_WIDTH:  # steer clear of what the chosen offset cannot stop short of
                k = self._creep(k, state.speed, limits[k // len(cfg.levels)][0])
                # the swap reads the head now (an offset it reads as clear is not blocked, whatever
                # the memory filled in): a remembered reading may be a flicker at the edge of the head's
                # range, and steering for it can leave the road where braking costs only speed
                caps = np.array([c for c, _ in limits])
                blocked = np.repeat((caps < v0) & np.isfinite(seen), len(cfg.levels))
                k = chooser.avoid(k, scores, blocked)
            else:
                self._creeping = False
            cap, fraction = limits[k // len(cfg.levels)]
            top = min(top, cap)
            if fraction > cfg.brake_fraction:  # too fast for the planning deceleration: brake harder
                driven = dataclasses.replace(cfg, brake_fraction=fraction)
        self.chosen = k
        self._drive = CandidateDrive(k, state.x, state.y, state.heading, float(v0), float(top))
        cand = build_candidates(route.xy, state.pose, v0, top, p, driven, only=k)  # the one driven
        target = float(cand.offset[0])
        a = self._anchor
        # a new target, or the car's arc length ran back (a loop's wrap): the move starts at the car
        if a is None or a[2] != target or cand.s0 < a[0] - p.length:
            a = self._anchor = (cand.s0, cand.d0, target, float(cand.ramp[0]))
        _, path = manoeuvre(polyline(route.xy), cand.s[0], *a)
        out: FloatArray = path
        out[:, 2] = align_heading(out[:, 2], state.heading)
        return out

    def _checked_scores(
        self, state: VehicleState, route: RouteView, perception: PerceptionOutput, v0: float, top: float
    ) -> tuple[FloatArray, FloatArray | None]:
        """The scores to choose by and the detector check's free distance per offset (None: no check):
        the network's scores as they are, or less the check's collision penalties (its assessment
        made once a frame, on the candidates from that frame's first tick)."""
        assert perception.scores is not None and self.candidates is not None
        if self.check is None or perception.free is None:
            return perception.scores, None
        if self._checked is None or self._checked[0] != perception.frame_stamp:
            cfg = self.candidates
            cand = build_candidates(route.xy, state.pose, v0, top, self.params, cfg)
            brake = cfg.brake_fraction * self.params.max_decel
            sight = sight_of(cfg, self.params)
            found = self.check.assess(perception.sighting, state, route, cand, brake, sight)
            self._checked = (perception.frame_stamp, found)
        found = self._checked[1]
        return perception.scores - found.penalty, found.free

    def _creep(self, k: int, speed: float, cap: float) -> int:
        """The candidate to drive for the chosen `k`: its offset's lowest moving level where `k` is a
        stop and the car creeps (it stood, and the free-distance cap `cap` m/s on that offset allows
        CREEP_CAP: the head sees room beyond the standoff), else `k`."""
        if self._grid[1][k] > 0.0 or cap < CREEP_CAP:
            self._creeping = False
            return k
        self._creeping = self._creeping or speed < STANDING
        return int(self._creep_to[k]) if self._creeping else k  # not yet: still braking for the stop

    def _project(self, state: VehicleState, route: RouteView) -> float:
        """Arc length (m) of the vehicle's projection on the route, searched near the last one, or
        along the whole route when the nearby foot point is further than JUMP_DISTANCE (the pose
        jumped: a relocalization, a soak restarting the route): searching only near the last one,
        the projection would take several ticks to catch up, each planning from a wrong place."""
        path = route.path
        xy = np.array(state.pose[:2])
        window = max(4.0 * self.params.max_speed, 10.0 * self.params.length)  # m around the last projection
        s0 = float(path.project(xy, self._hint, window if self._hint is not None else np.inf))
        if self._hint is not None and float(np.hypot(*(path.sample(s0)[:2] - xy))) > JUMP_DISTANCE:
            s0 = float(path.project(xy))
        self._hint = s0
        return s0

    def _desired(self, state: VehicleState, route: RouteView, c: float, speeds: FloatArray, dt: float) -> FloatArray:
        """z_d = z_ref + z_c, [N, 3] in the map frame (see the class docstring)."""
        path = route.path
        s0 = self._project(state, route)
        ref = path.sample(s0 + np.cumsum(speeds * dt))
        ref[:, 2] = align_heading(ref[:, 2], state.heading)
        # the route's mean curvature over the horizon: tangent change over arc length (exact on an arc)
        travel = float(speeds.sum() * dt)
        travel -= float(speeds[0] * dt)  # ref[0] is already one step ahead
        c_ref = float(ref[-1, 2] - ref[0, 2]) / travel if travel > 1e-3 else 0.0
        dev = arc_trajectory(c, speeds, dt) - arc_trajectory(c_ref, speeds, dt)  # vehicle frame
        ch, sh = math.cos(state.heading), math.sin(state.heading)
        out = ref.copy()
        out[:, 0] += ch * dev[:, 0] - sh * dev[:, 1]
        out[:, 1] += sh * dev[:, 0] + ch * dev[:, 1]
        out[:, 2] += dev[:, 2]
        return out


def _lateral(route: RouteView, s: float, state: VehicleState) -> float:
    """m: the car's offset to the left of the route's point at arc length `s` (its projection)."""
    x, y, heading = route.path.sample(s)
    return float(math.cos(heading) * (state.y - y) - math.sin(heading) * (state.x - x))


def _lowest_moving(offsets: FloatArray, levels: FloatArray) -> NDArray[np.intp]:
    """[K] candidate indices: for each candidate, the one of its offset at the lowest speed level above 0."""
    moving_level = np.where(levels > 0.0, levels, np.inf)
    same = offsets[:, None] == offsets[None, :]  # [K, K]
    out: NDArray[np.intp] = np.argmin(np.where(same, moving_level[None, :], np.inf), axis=1)
    return out


def arc_trajectory(c: float, speeds: FloatArray, dt: float) -> FloatArray:
    """[n, 3] states (x, y, heading) in the vehicle frame along the arc of curvature c, travelled
    at `speeds` (the paper's desired path of `perception.geometry.desired_path`, with a speed
    profile instead of a constant speed)."""
    s = np.cumsum(speeds * dt)  # arc length, m
    theta = c * s
    x = s * np.sinc(theta / np.pi)  # sin(c s) / c, exact at c = 0
    y = s * 0.5 * theta * np.sinc(theta / (2 * np.pi)) ** 2  # (1 - cos(c s)) / c
    out: FloatArray = np.column_stack((x, y, theta))
    return out


class LvdPerceptionLike(Protocol):
    """What LVD-NMPC needs of `perception.inference.LvdPerception`."""

    def on_frame(
        self,
        image_rgb: Image,
        stamp: float,
        state: tuple[float, float, float, float, float],
        route_xy_world: FloatArray,
    ) -> _CwOutput: ...

    def reset(self) -> None: ...


class _CwOutput(Protocol):
    @property
    def c(self) -> float: ...

    @property
    def w(self) -> float: ...

    @property
    def scores(self) -> FloatArray | None: ...

    @property
    def free(self) -> FloatArray | None: ...


def _memory_state(state: VehicleState) -> tuple[float, float, float, float, float]:
    return (state.x, state.y, state.heading, state.speed, state.steer)
