"""The Dynamic Window Approach (Fox, Burgard, Thrun 1997) with ROS dwa_local_planner scoring.

Samples constant commands (v, omega) in the dynamic window reachable within one control period,
rolls each out on the kinematic model for `sim_time`, rejects those that collide with a circular
obstacle, and scores the rest as dwa_local_planner does:

    cost = path_distance_bias * d_path + goal_distance_bias * d_goal + occdist_scale * obstacle_cost

d_path: distance of the trajectory's end to the reference path (m); d_goal: distance of its end to
the local goal (the path point `lookahead` ahead of the vehicle, or the path's end) (m);
obstacle_cost: the costmap value (0..252) of the closest approach, inflated as costmap_2d does,
252 exp(-cost_scaling_factor (d - inscribed)). ROS measures the distances in grid cells and scales
the biases by the resolution; here they are in metres, which is the same thing. The chosen command
is then extended into the desired trajectory the MPC tracks: N points of dt, shape (N, 3).
Vectorized over all samples with numpy; pure computation.

In ROS the global planner routes the path round an obstacle and the local planner follows it; a
path straight through an obstacle leaves plain DWA in a local minimum (it stops in front). So the
local window of the path is re-routed here the way a global planner would: the points inside a
cluster of (inflated) obstacles are pushed sideways along the path normal, on one side per cluster,
to `detour_margin` beyond the collision radius. The side is the one the vehicle is already on, or,
dead centre, the one whose detour is free (left on a tie). Where a pushed point still lies in an
obstacle no detour is free there: the path is cut before it, the local goal becomes the last free
point, and the planner stops in front of the blockage.

Made strong and fair for the evaluation (issue 18), on top of dwa_local_planner:
- the footprint is the car's rectangle (length x width, centred on the pose), not a circle;
- the road: rollouts whose footprint comes within `edge_margin` of a road edge (`RoadLimits.width`)
  over `sim_time` are rejected, nearness to the edges is a cost like the obstacles', and the
  re-routed path keeps within the road (a side whose detour leaves it counts as blocked);
- speed: capped by the route's limit, the route's curvature (lateral acceleration
  `lat_accel` x max_decel), the detour speed near a detour, the stopping distance to the first
  blocked point of the path, a lead car (below) and the sight (a stop within what is seen);
- a rollout long enough to stop: each sample is rolled out until it could have stopped at
  `decel` x max_decel after the powertrain's lag, and is admissible only if its first contact
  with an obstacle (moving ones at their constant velocity) lies beyond that stop (Fox et al.'s
  admissible velocities);
- a lead car: an obstacle moving along the path in the lane ahead is followed at `time_gap`
  (kept out of the detour), not driven round.
Obstacles are [K, 3] circles (x, y, radius) or [K, 5] with their velocity (vx, vy, m/s).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from control.dwa_geometry import (
    box_obstacle,
    detour_distance,
    edge_clearance,
    footprint_clearance,
    reroute,
    smooth_offsets,
)
from control.dwa_kernels import load_kernels, nearest_distance_kernel
from control.reference import Path
from vehicle.model import max_slip
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]


class DwaSettings(BaseModel):
    """dwa_local_planner's defaults, where it has one."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sim_time: float = Field(default=1.7, gt=0, description="rollout time, s")
    sim_granularity: float = Field(default=0.1, gt=0, description="rollout step, s")
    control_period: float = Field(default=0.1, gt=0, description="the window: what is reachable within this, s")
    vx_samples: int = Field(default=6, ge=1, description="speed samples in the dynamic window")
    vth_samples: int = Field(default=20, ge=1, description="yaw-rate samples in the dynamic window")
    path_distance_bias: float = Field(default=32.0, ge=0, description="cost weight of the distance to the path, per m")
    goal_distance_bias: float = Field(
        default=24.0, ge=0, description="cost weight of the distance to the local goal, per m"
    )
    occdist_scale: float = Field(default=0.01, ge=0, description="cost weight of the obstacle costmap value (0..252)")
    cost_scaling_factor: float = Field(default=10.0, gt=0, description="costmap inflation decay, 1/m")
    inflation_radius: float = Field(default=0.55, ge=0, description="costmap inflation beyond the footprint, m")
    safety_margin: float = Field(default=0.05, ge=0, description="added to the footprint radius for collision, m")
    lookahead: float | None = Field(
        default=None, gt=0, description="local goal distance along the path, m; None: sim_time * max_speed"
    )
    horizon_steps: int = Field(default=30, ge=1, description="N of the produced desired trajectory")
    dt: float = Field(default=0.1, gt=0, description="step of the produced desired trajectory, s")
    goal_tolerance: float = Field(default=0.1, gt=0, description="within this of the path's end the plan is to stop, m")
    detour: bool = Field(default=True, description="re-route the path round obstacles on it (else plain DWA)")
    detour_margin: float = Field(default=0.1, ge=0, description="re-routed path beyond the collision radius, m")
    track_margin: float = Field(
        default=0.15, ge=0, description="added to the safety margin for the MPC's tracking error, vehicle widths"
    )
    detour_slope: float = Field(default=0.15, gt=0, description="steepest ramp of the re-routed path, m per m")
    detour_speed: float = Field(default=0.33, gt=0, description="speed near a detour, fraction of max_speed")
    decel: float = Field(default=0.8, gt=0, le=1, description="planning deceleration, fraction of max_decel")
    lat_accel: float = Field(default=0.5, gt=0, description="lateral acceleration on curves, fraction of max_decel")
    stop_margin: float = Field(default=0.4, ge=0, description="left before an obstacle when stopped, vehicle lengths")
    edge_margin: float = Field(default=0.15, ge=0, description="kept from the road edge, vehicle widths")
    edge_scale: float = Field(default=20.0, ge=0, description="cost of the edge's nearness at zero clearance")
    edge_scaling_factor: float = Field(default=3.0, gt=0, description="decay of the edge cost, 1/m")
    time_gap: float = Field(default=1.5, gt=0, description="gap kept to a lead car, s")
    lead_speed: float = Field(default=1.0, ge=0, description="faster along the path than this: a lead car, m/s")
    lead_lateral: float = Field(default=1.0, gt=0, description="lead car's offset from the path within, widths")
    max_rollout: float = Field(default=8.0, gt=0, description="longest stopping rollout, s")
    aim_bias: float = Field(default=0.5, ge=0, description="cost of the slip's difference to the goal's bearing, 1/rad")


@dataclass(frozen=True)
class RoadLimits:
    """What the planner knows of the road besides its centreline (the route's map)."""

    width: Callable[[FloatArray], FloatArray] | None  # m, edge to edge at arc length s of the path; None: no edges
    speed_limit: float  # m/s


@dataclass(frozen=True)
class DwaResult:
    speed: float  # chosen v, m/s
    slip: float  # chosen omega, rad
    desired: FloatArray  # [N, 3] desired trajectory for the MPC
    rollout: FloatArray  # [T + 1, 3] the chosen sample's rollout over sim_time
    cost: float
    n_valid: int  # samples that did not collide
    blocked: bool  # every sample collided: the plan is to brake on the current heading
    at_goal: bool
    speed_cap: float = math.inf  # m/s, the cap on the speed this step (limit, curve, stop, lead)
    lead_gap: float = math.inf  # m, front to the lead car's near side (inf: none)


class Dwa:
    """DWA local planner for one vehicle."""

    def __init__(self, params: VehicleParams, settings: DwaSettings | None = None) -> None:
        self.params = params
        self.settings = settings or DwaSettings()
        self._slip_max = max_slip(params)
        self._slip_rate = params.max_steer_rate * params.cg_to_rear / params.wheelbase
        self.footprint = (params.length, params.width)  # m, the rectangle centred on the pose
        self.last_scores: dict[str, FloatArray] = {}
        load_kernels()  # compiled now, not in the first control step

    def _rollout(self, z0: FloatArray, v: FloatArray, om: FloatArray, steps: int, dt: float) -> FloatArray:
        """States [S, steps + 1, 3] under constant (v, om) per sample (vectorized over samples)."""
        lr = self.params.cg_to_rear
        out = np.empty((v.size, steps + 1, 3))
        out[:, 0] = z0
        # constant command: heading is linear in time, positions by explicit Euler like vehicle.model.step
        rate = v * np.sin(om) / lr
        t = np.arange(steps) * dt
        rho = z0[2] + rate[:, None] * t[None, :]  # [S, steps]
        course = rho + om[:, None]
        out[:, 1:, 0] = z0[0] + np.cumsum(dt * v[:, None] * np.cos(course), axis=1)
        out[:, 1:, 1] = z0[1] + np.cumsum(dt * v[:, None] * np.sin(course), axis=1)
        out[:, 1:, 2] = z0[2] + rate[:, None] * (t + dt)[None, :]
        return out

    def plan(
        self,
        state: ArrayLike,
        command: ArrayLike,
        path: Path,
        obstacles: ArrayLike = (),
        path_hint: float | None = None,
        road: RoadLimits | None = None,
        sight: float = math.inf,
    ) -> DwaResult:
        """Choose a command and the desired trajectory.

        state: z = (x, y, rho); command: the current (v, omega); path: the reference route (its
        centreline); obstacles: [K, 3] circles (x, y, radius) or [K, 5] with (vx, vy); road: the
        route's width and speed limit (None: no edges, the vehicle's max_speed); sight: how far
        ahead of the vehicle's centre obstacles are seen (m): no faster than stops within it.
        """
        s = self.settings
        p = self.params
        z0 = np.asarray(state, dtype=float).reshape(3)
        v0, om0 = np.asarray(command, dtype=float).reshape(2)
        obs = _as_moving(obstacles)
        s_now = float(
            path.project(z0[:2], path_hint, 10.0 * p.max_speed * s.sim_time if path_hint is not None else np.inf)
        )
        at_goal = (
            path.length - s_now < s.goal_tolerance
            and float(np.hypot(*(path.points[-1] - z0[:2]))) < 2.0 * s.goal_tolerance + 0.5 * p.width
        )
        a_plan = s.decel * p.max_decel
        lag = p.speed_time_constant  # s: the powertrain's lag before the braking acts
        v_limit = min(p.max_speed, road.speed_limit if road is not None else p.max_speed)
        lookahead = s.lookahead if s.lookahead is not None else s.sim_time * p.max_speed
        stop_reach = v0 * lag + v0 * v0 / (2.0 * a_plan) + (1.0 + s.stop_margin) * p.length
        ahead = max(2.0 * lookahead, stop_reach + lookahead)

        # the local window of the path, sampled finely, re-routed round the obstacles (not the lead car)
        res = max(0.02, 0.125 * p.width)
        s_win = np.arange(max(0.0, s_now - lookahead), min(path.length, s_now + ahead) + res, res)
        s_win = np.minimum(s_win, path.length)
        samples = path.sample(s_win)
        normal = np.stack((-np.sin(samples[:, 2]), np.cos(samples[:, 2])), axis=1)
        half = 0.5 * np.asarray(road.width(s_win), dtype=float) if road is not None and road.width else None
        edge = s.edge_margin * p.width
        limit = half - 0.5 * p.width - edge if half is not None else None  # m, the centre's lateral room
        lead_i, lead_gap = self._lead(obs, samples, s_win, s_now)
        static = np.delete(obs, lead_i, axis=0) if lead_i is not None else obs
        pts = samples[:, :2]
        margin = s.safety_margin + s.track_margin * p.width  # m, kept from obstacles
        inflated = static[:, 2] + 0.5 * p.width + margin
        offset = np.zeros(s_win.size)
        pushed_off = offset  # m, the pushed points' offsets before the ramps
        if static.shape[0] and s.detour:
            pushed = reroute(pts, samples[:, 2], z0[:2], static[:, :2], inflated, inflated + s.detour_margin, limit)
            pushed_off = ((pushed - pts) * normal).sum(axis=1)
            # no ramp towards a detour off the road: the path runs on into the blockage, and stops there
            ok = np.abs(pushed_off) <= limit + 1e-9 if limit is not None else np.ones(s_win.size, dtype=bool)
            offset = smooth_offsets(s_win, np.where(ok, pushed_off, 0.0), s.detour_slope)
            pts = pts + offset[:, None] * normal
        free = np.ones(pts.shape[0], dtype=bool)
        if static.shape[0]:
            gap_pts = np.hypot(pts[:, None, 0] - static[:, 0], pts[:, None, 1] - static[:, 1]) - inflated
            free &= gap_pts.min(axis=1) > 0.0
        if limit is not None:
            # off the road where the pushed points are, not where the ramp towards them is: a road-wide
            # wall's ramp leaves the road metres before it, and the stop was made that far short
            free &= np.abs(pushed_off) <= limit + 1e-9
        s_block = math.inf
        blocked_ahead = np.nonzero(~free & (s_win >= s_now))[0]
        if blocked_ahead.size and s.detour:  # no free detour: the path ends before the first blocked point
            s_block = float(s_win[blocked_ahead[0]])
            free[blocked_ahead[0] :] = False
        if not np.any(free):
            free[:] = True

        v_cap = self._speed_cap(path, s_now, s_win, offset, v0, v_limit, s_block, lead_gap, obs, lead_i)
        if math.isfinite(sight):  # v lag + v^2 / 2a within the sight, less the front and the stand-off
            room = max(0.0, sight - (0.5 + s.stop_margin) * p.length)
            v_cap = min(v_cap, a_plan * (-lag + math.sqrt(lag * lag + 2.0 * room / a_plan)))
        # the dynamic window, its speeds capped
        period = s.control_period
        v_lo = max(0.0, v0 - p.max_decel * period)
        v_hi = max(v_lo, min(v_cap, v0 + p.max_accel * period))
        o_lo = max(-self._slip_max, om0 - self._slip_rate * period)
        o_hi = min(self._slip_max, om0 + self._slip_rate * period)
        vs = np.linspace(v_lo, v_hi, s.vx_samples) if s.vx_samples > 1 and v_hi > v_lo else np.array([v_hi])
        oms = np.linspace(o_lo, o_hi, s.vth_samples) if s.vth_samples > 1 else np.array([0.5 * (o_lo + o_hi)])
        grid_v, grid_o = np.meshgrid(vs, oms, indexing="ij")
        vv, oo = grid_v.ravel(), grid_o.ravel()

        steps = max(1, round(s.sim_time / s.sim_granularity))
        dt = s.sim_time / steps
        # rolled out until it could have stopped: the admissible speeds of Fox et al.
        t_stop = lag + v_hi / a_plan + dt
        long_steps = max(steps, min(math.ceil(t_stop / dt), math.ceil(s.max_rollout / dt)))
        traj = self._rollout(z0, vv, oo, long_steps, dt)  # [S, T+1, 3]
        t_k: FloatArray = np.arange(long_steps + 1, dtype=float) * dt
        near = self._near(obs, z0, v_hi * t_k[-1] + p.length)
        clear_t = footprint_clearance(traj, near, t_k, p.length, p.width)  # [S, T+1]
        now = float(clear_t[0, 0])
        # already within the safety margin (a tracking controller may cut a corner) or even overlapping
        # a track (one the car stands in is misplaced or a false one: a real box there would have
        # been a collision): the samples that get no closer are still valid, so the planner can
        # leave instead of braking where it is (and stalling beside a box)
        hit = clear_t < min(margin, now)
        first = np.where(hit.any(axis=1), hit.argmax(axis=1), long_steps + 1)
        travel = vv * t_k[np.minimum(first, long_steps)]  # m, to the first contact
        need = vv * lag + vv * vv / (2.0 * a_plan) + s.stop_margin * p.length * (vv > 1e-6)
        collide = (first <= steps) | ((first <= long_steps) & (travel < need))
        clearance = clear_t[:, : steps + 1].min(axis=1)
        occ = np.where(
            clearance > s.inflation_radius, 0.0, 252.0 * np.exp(-s.cost_scaling_factor * np.maximum(clearance, 0.0))
        )
        edge_cost = np.zeros(vv.size)
        contact = first.copy()  # rollout step of each sample's first obstacle contact or edge crossing
        if half is not None:
            guess = (s_now - s_win[0] + vv[:, None] * t_k[None, : steps + 1]) / res
            ref_idx = np.clip(np.rint(guess).astype(np.intp), 0, s_win.size - 1)
            search = max(2, round(2.0 * p.length / res))
            e = edge_clearance(traj[:, : steps + 1], ref_idx, samples, half, p.length, p.width, search)
            e_min = e.min(axis=1)
            off = e < min(edge, float(e[0, 0]))
            crosses = off.any(axis=1)
            collide |= crosses
            contact = np.minimum(contact, np.where(crosses, off.argmax(axis=1), long_steps + 1))
            edge_cost = s.edge_scale * np.exp(-s.edge_scaling_factor * np.maximum(e_min - edge, 0.0))

        end = traj[:, steps, :2]
        fp = pts[free]
        d_path = nearest_distance_kernel(np.ascontiguousarray(end), np.ascontiguousarray(fp))  # m, to the free path
        # the local goal: the first free path point at least `lookahead` ahead (else the last free one)
        s_free = s_win[free]
        nxt = np.nonzero(s_free >= min(s_now + lookahead, path.length) - 1e-9)[0]
        goal = fp[nxt[0]] if nxt.size else fp[-1]
        # goal distance around the obstacles (ROS propagates it through free cells)
        d_goal = detour_distance(end, goal, static[:, :2], inflated)
        cost = s.path_distance_bias * d_path + s.goal_distance_bias * d_goal + s.occdist_scale * occ + edge_cost
        # standing, every slip ends at the same place: turn the wheels towards the local goal, else
        # the tie keeps the slip at the window's edge (into a kerb) and the car stalls there
        aim = math.atan2(goal[1] - z0[1], goal[0] - z0[0]) - z0[2]
        om_aim = float(np.clip(math.remainder(aim, 2.0 * math.pi), -self._slip_max, self._slip_max))
        cost = cost + s.aim_bias * np.abs(oo - om_aim)
        cost = np.where(collide, np.inf, cost)
        n_valid = int(np.count_nonzero(~collide))
        self.last_scores = {"v": vv, "omega": oo, "d_path": d_path, "d_goal": d_goal, "occ": occ, "cost": cost}

        if n_valid == 0 or at_goal:
            # brake: at the goal on the current heading (the current slip, within the window); when
            # every sample collides, with the slip whose braking rollout meets an obstacle or the
            # road's edge last (then the one that keeps most clearance): the current slip in a bend
            # would carry the car off the road while it brakes
            v_b = v_lo
            o_b = float(np.clip(om0, o_lo, o_hi))
            if n_valid == 0:
                slow = np.nonzero(vv <= v_lo + 1e-9)[0]
                room = np.minimum(clear_t[slow].min(axis=1), e_min[slow] if half is not None else np.inf)
                o_b = float(oo[slow[np.lexsort((room, contact[slow]))[-1]]])
            best_v, best_o, best_cost = v_b, o_b, float("inf") if n_valid == 0 else 0.0
            chosen = self._rollout(z0, np.array([v_b]), np.array([o_b]), steps, dt)[0]
            desired = self._desired(z0, v_b, o_b, 0.0)
        else:
            i = int(np.argmin(cost))
            best_v, best_o, best_cost = float(vv[i]), float(oo[i]), float(cost[i])
            chosen = traj[i, : steps + 1]
            desired = self._desired(z0, best_v, best_o, v_cap)
        return DwaResult(
            speed=best_v,
            slip=best_o,
            desired=desired,
            rollout=chosen,
            cost=best_cost,
            n_valid=n_valid,
            blocked=n_valid == 0,
            at_goal=at_goal,
            speed_cap=v_cap,
            lead_gap=lead_gap,
        )

    def _near(self, obs: FloatArray, z0: FloatArray, reach: float) -> FloatArray:
        """The obstacles a rollout of `reach` metres could touch (moving ones over the rollout)."""
        if obs.shape[0] == 0:
            return obs
        motion = np.hypot(obs[:, 3], obs[:, 4]) * self.settings.max_rollout
        d = np.hypot(obs[:, 0] - z0[0], obs[:, 1] - z0[1]) - obs[:, 2] - motion
        out: FloatArray = obs[d < reach + self.params.length]
        return out

    def _lead(self, obs: FloatArray, samples: FloatArray, s_win: FloatArray, s_now: float) -> tuple[int | None, float]:
        """The lead car: the nearest obstacle ahead moving along the path in the lane (its index, and
        the gap from the vehicle's front to its near side, m), or (None, inf)."""
        s = self.settings
        p = self.params
        if obs.shape[0] == 0 or s_win.size == 0:
            return None, math.inf
        d2 = (samples[None, :, 0] - obs[:, None, 0]) ** 2 + (samples[None, :, 1] - obs[:, None, 1]) ** 2
        k = d2.argmin(axis=1)
        h = samples[k, 2]
        along = obs[:, 3] * np.cos(h) + obs[:, 4] * np.sin(h)
        lateral = np.sqrt(d2[np.arange(obs.shape[0]), k])
        gap = s_win[k] - s_now - obs[:, 2] - 0.5 * p.length
        cand = (along > s.lead_speed) & (lateral < s.lead_lateral * p.width) & (s_win[k] > s_now)
        if not np.any(cand):
            return None, math.inf
        i = int(np.argmin(np.where(cand, gap, np.inf)))
        return i, float(gap[i])

    def _speed_cap(
        self,
        path: Path,
        s_now: float,
        s_win: FloatArray,
        offset: FloatArray,
        v0: float,
        v_limit: float,
        s_block: float,
        lead_gap: float,
        obs: FloatArray,
        lead_i: int | None,
    ) -> float:
        """The highest speed now (m/s): the route's limit, its curves and the detours ahead (reached
        braking at the planning deceleration after the lag), the stop before the first blocked point,
        and the time gap to a lead car."""
        s = self.settings
        p = self.params
        a = s.decel * p.max_decel
        lag = p.speed_time_constant
        cap = v_limit
        ahead = s_win >= s_now
        dist = np.maximum(s_win[ahead] - s_now - v0 * lag, 0.0)  # m, to each point ahead, less the lag
        if dist.size:  # curves of the route (its polyline's turning over 2 m chords)
            kappa = np.abs(_curvature(path, s_win[ahead]))
            v_curve = np.sqrt(s.lat_accel * p.max_decel / np.maximum(kappa, 1e-9))
            cap = min(cap, float(np.min(np.sqrt(v_curve**2 + 2.0 * a * dist))))
        side = np.abs(offset[ahead]) > 0.05 * p.width  # detours: the re-routed path leaves the route
        if np.any(side):
            v_side = s.detour_speed * p.max_speed
            cap = min(cap, float(np.min(np.sqrt(v_side**2 + 2.0 * a * dist[side]))))
        stand = s.stop_margin * p.length
        if math.isfinite(s_block):  # the front stops `stand` before the first blocked point
            gap = s_block - s_now - 0.5 * p.length - stand - v0 * lag
            cap = min(cap, math.sqrt(2.0 * a * max(0.0, gap)))
        if lead_i is not None:
            v_o = float(np.hypot(obs[lead_i, 3], obs[lead_i, 4]))
            d0 = stand + s.time_gap * v_o
            if lead_gap > d0:
                v_f = math.sqrt(v_o**2 + 2.0 * a * max(0.0, lead_gap - d0 - v0 * lag))
            else:
                v_f = v_o * max(0.0, (lead_gap - stand) / max(d0 - stand, 1e-6))
            cap = min(cap, v_f)
        return max(0.0, cap)

    def _desired(self, z0: FloatArray, v: float, om: float, v_target: float) -> FloatArray:
        """The chosen command over the MPC horizon: the arc for sim_time, then straight on; the
        speed from v towards v_target at max_decel where that is lower (0: a stop)."""
        s = self.settings
        n, dt = s.horizon_steps, s.dt
        t = np.arange(n) * dt
        speed = np.maximum(v - self.params.max_decel * (t + dt), v_target) if v_target < v else np.full(n, v)
        om_t = np.where(t < s.sim_time, om, 0.0)
        rate = speed * np.sin(om_t) / self.params.cg_to_rear
        rho_before = z0[2] + np.concatenate(([0.0], np.cumsum(rate * dt)[:-1]))
        course = rho_before + om_t
        out = np.empty((n, 3))
        out[:, 0] = z0[0] + np.cumsum(dt * speed * np.cos(course))
        out[:, 1] = z0[1] + np.cumsum(dt * speed * np.sin(course))
        out[:, 2] = rho_before + rate * dt
        return out


def _as_moving(obstacles: ArrayLike) -> FloatArray:
    """Obstacles as [K, 5] (x, y, radius, vx, vy): circles [K, 3] get zero velocity."""
    a = np.asarray(obstacles, dtype=float)
    if a.size == 0:
        return np.zeros((0, 5))
    if a.ndim != 2 or a.shape[1] not in (3, 5):
        raise ValueError(f"obstacles must be [K, 3] circles or [K, 5] with velocity, not {a.shape}")
    return a if a.shape[1] == 5 else np.hstack((a, np.zeros((a.shape[0], 2))))


def _curvature(path: Path, s: FloatArray, chord: float = 2.0) -> FloatArray:
    """The path's curvature at arc lengths s (1/m): its heading change over `chord` metres."""
    h0 = path.sample(np.clip(s - 0.5 * chord, 0.0, path.length))[:, 2]
    h1 = path.sample(np.clip(s + 0.5 * chord, 0.0, path.length))[:, 2]
    out: FloatArray = np.angle(np.exp(1j * (h1 - h0))) / chord
    return out


__all__ = ["Dwa", "DwaResult", "DwaSettings", "RoadLimits", "box_obstacle"]
