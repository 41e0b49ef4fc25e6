"""A privileged expert driver (the paper's "human driver"): it sees the true map and obstacles.

Steering: pure pursuit of the centre of mass on the centreline shifted by a planned lateral offset
d(s) that sidesteps passable obstacles with a margin. Speed: the lowest of a curve profile
(lateral-acceleration limit, braking ahead of curves and to a stop at the goal), a sidestep speed
near obstacles it passes, a stop before a blocking obstacle and car following behind other
vehicles.

`run_episode` drives it through a `World` with the `Plant` and `ActuatorLag` (the ECUs' lags),
checking collision / off-road / goal; `path_labels` gives the paper's labels (c, w): c from a fit
y = a + b x + 0.5 c x^2 of the driven path over the next 3 s in the vehicle frame, w = v / v_max.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vehicle.model import slip_to_steer
from vehicle.params import VehicleParams
from vehicle.sim.plant import ActuatorLag, Plant
from vehicle.sim.routes import Road
from vehicle.sim.world import Outcome, StaticObstacle, World

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ExpertConfig:
    lat_accel: float = 2.5  # m/s^2, capped at half the vehicle's max_decel
    brake_fraction: float = 0.45  # planning deceleration, fraction of max_decel
    lookahead_time: float = 0.6  # s
    lookahead_wheelbases: float = 2.0  # minimum lookahead, wheelbases
    obstacle_margin: float = 0.5  # vehicle widths between the vehicle and an obstacle it passes
    edge_margin: float = 0.2  # vehicle widths between the vehicle and the road edge
    standoff: float = 1.0  # vehicle lengths left before a blocking obstacle / a vehicle ahead
    time_gap: float = 1.5  # s, car following
    sidestep_speed: float = 0.33  # fraction of max_speed while passing an obstacle
    ramp_time: float = 2.0  # s at the sidestep speed: length of the lateral ramps
    horizon: float = 3.0  # s, label horizon


@dataclass(frozen=True)
class _Passable:
    s_lo: float
    s_hi: float
    offset: float  # planned lateral offset of the vehicle alongside


@dataclass(frozen=True)
class Other:
    """Another vehicle as the expert knows it."""

    s: float  # arc length of its centre, m
    speed: float  # m/s
    length: float  # m
    stops: bool  # it brakes to a stop before a blocking obstacle (queued behind it: blocked)


@dataclass
class Expert:
    world: World
    config: ExpertConfig = field(default_factory=ExpertConfig)
    blocked: bool = False  # the last command stops before a blocking obstacle

    def __post_init__(self) -> None:
        p = self.world.params
        cfg = self.config
        road = self.world.road
        self.a_brake = cfg.brake_fraction * p.max_decel
        self.a_lat = min(cfg.lat_accel, 0.5 * p.max_decel)
        self.v_max = min(p.max_speed, road.speed_limit)
        self.v_side = cfg.sidestep_speed * p.max_speed
        self.ramp = max(4 * p.length, cfg.ramp_time * self.v_side)
        self.profile = _speed_profile(road, self.v_max, self.a_lat, self.a_brake)
        self.kappa = 0.0  # 1/m, the path curvature of the last steering command (pure pursuit)
        self.passable: list[_Passable] = []
        self.blocking: list[float] = []  # s of the near face of each blocking obstacle
        self.plan_around(self.world.static)

    def plan_around(self, obstacles: Sequence[StaticObstacle]) -> None:
        """Plan the sidesteps and stops for these static obstacles (the privileged expert: all of
        the world's; a limited one: those it has seen)."""
        p = self.world.params
        cfg = self.config
        road = self.world.road
        self.passable = []
        self.blocking = []
        hw = 0.5 * p.width
        m_o, m_e = cfg.obstacle_margin * p.width, cfg.edge_margin * p.width
        for ob in obstacles:
            c = ob.box.corners()
            proj = road.project(c[:, 0], c[:, 1], s_hint=ob.s, window=4 * p.length)
            s_lo, s_hi = float(proj.s.min()), float(proj.s.max())
            d_lo, d_hi = float(proj.lateral.min()), float(proj.lateral.max())
            half = 0.5 * float(np.min(road.width_at(np.linspace(s_lo - p.length, s_hi + p.length, 7))))
            band_lo, band_hi = -half + hw + m_e, half - hw - m_e
            options = []
            right_hi = min(band_hi, d_lo - hw - m_o)  # pass on the right of it
            if right_hi >= band_lo:
                options.append(min(0.0, right_hi))
            left_lo = max(band_lo, d_hi + hw + m_o)  # pass on the left of it
            if left_lo <= band_hi:
                options.append(max(0.0, left_lo))
            if ob.blocking or not options:
                self.blocking.append(s_lo)
            else:
                d = min(options, key=abs)
                self.passable.append(_Passable(s_lo, s_hi, d))
        self.blocking.sort()

    # -- planning ------------------------------------------------------------------------------
    def lateral_plan(self, s: FloatArray) -> FloatArray:
        """Planned lateral offset d(s)."""
        p = self.world.params
        d = np.zeros_like(s)
        lead = 1.5 * p.length + self.config.lookahead_time * self.v_side + 2 * p.wheelbase
        tail = 1.0 * p.length
        for ob in self.passable:
            a, b = ob.s_lo - lead, ob.s_hi + tail
            w = np.clip(np.minimum((s - (a - self.ramp)) / self.ramp, ((b + self.ramp) - s) / self.ramp), 0.0, 1.0)
            w = 0.5 - 0.5 * np.cos(np.pi * w)  # smooth ramp
            contrib = w * ob.offset
            d = np.where(np.abs(contrib) > np.abs(d), contrib, d)
        return d

    def speed_limit(self, s: float, speed: float, t: float) -> float:
        p = self.world.params
        road = self.world.road
        preview = s + speed * p.speed_time_constant
        v = float(np.interp(min(preview, road.length), road.s, self.profile))
        front = s + 0.5 * p.length
        stand = self.config.standoff * p.length
        self.blocked = False
        for s_block in self.blocking:
            if s_block > front - 0.5 * p.length:
                gap = s_block - front - stand - speed * p.speed_time_constant
                v_b = math.sqrt(2 * self.a_brake * max(0.0, gap))
                if v_b < v:
                    v = v_b
                    self.blocked = True
                break
        lead = 1.5 * p.length + self.config.lookahead_time * self.v_side + 2 * p.wheelbase
        for ob in self.passable:
            zone_start = ob.s_lo - lead - self.ramp
            zone_end = ob.s_hi + self.ramp
            if zone_end < s:
                continue
            dist = max(0.0, zone_start - front - speed * p.speed_time_constant)
            v = min(v, math.sqrt(self.v_side**2 + 2 * self.a_brake * dist))
        for other in self.others(t):
            rear = other.s - 0.5 * other.length
            if rear < s - 0.5 * p.length:
                continue
            gap = rear - front
            v_o = other.speed
            d0 = stand + self.config.time_gap * v_o
            if gap > d0:
                v_f = math.sqrt(v_o**2 + 2 * self.a_brake * max(0.0, gap - d0 - speed * p.speed_time_constant))
            else:
                v_f = v_o * max(0.0, (gap - stand) / max(d0 - stand, 1e-6))
            if v_f < v:
                v = v_f
                # Queued behind a vehicle that stops for a blocking obstacle: blocked as well.
                self.blocked = other.stops and gap < 3 * d0 + stand
        return max(0.0, v)

    def others(self, t: float) -> list[Other]:
        """The other vehicles on the road at time t as the expert knows them (privileged: all)."""
        road = self.world.road
        return [
            Other(o.s_at(t), o.speed_at(t), o.length, o.stop_s is not None)
            for o in self.world.dynamic
            if o.active(road, t)
        ]

    def act(self, pose: tuple[float, float, float], speed: float, t: float, s: float) -> tuple[float, float]:
        """(front-wheel angle command, rad; speed command, m/s) for the pose at arc length s."""
        p = self.world.params
        road = self.world.road
        x, y, rho = pose
        ld = max(self.config.lookahead_wheelbases * p.wheelbase, self.config.lookahead_time * speed)
        s_t = min(s + ld, road.length + ld)
        if s_t <= road.length:
            target = road.pose_at(s_t, float(self.lateral_plan(np.array([s_t]))[0]))
            tx, ty = float(target[0]), float(target[1])
        else:  # past the end: aim along the final heading
            end = road.pose_at(road.length)
            extra = s_t - road.length
            tx, ty = float(end[0] + extra * math.cos(end[2])), float(end[1] + extra * math.sin(end[2]))
        dx, dy = tx - x, ty - y
        lx = math.cos(rho) * dx + math.sin(rho) * dy
        ly = -math.sin(rho) * dx + math.cos(rho) * dy
        kappa = 2.0 * ly / max(lx * lx + ly * ly, 1e-9)
        self.kappa = kappa
        slip = math.asin(max(-1.0, min(1.0, kappa * p.cg_to_rear)))
        steer = float(slip_to_steer(slip, p))
        return steer, self.speed_limit(s, speed, t)


def _speed_profile(road: Road, v_max: float, a_lat: float, a_brake: float) -> FloatArray:
    """Highest speed at each centreline sample: curves, braking ahead of them, stop at the end."""
    k = np.abs(road.curvature)
    vc2 = np.minimum(v_max**2, a_lat / np.maximum(k, 1e-9))
    vc2[-1] = 0.0
    ds = road.ds
    out = vc2.copy()
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(out[i], out[i + 1] + 2 * a_brake * ds)
    result: FloatArray = np.sqrt(out)
    return result


@dataclass
class Episode:
    outcome: Outcome
    t: FloatArray
    x: FloatArray
    y: FloatArray
    heading: FloatArray
    speed: FloatArray
    steer: FloatArray
    s: FloatArray
    speed_cmd: FloatArray  # m/s, the expert's speed command at each sample (the last: the speed held)

    def labels(self, max_speed: float, horizon: float = 3.0) -> tuple[FloatArray, FloatArray]:
        """The (c, w) labels of every sample of this episode (see `path_labels`)."""
        return path_labels(self.t, self.x, self.y, self.heading, self.speed, max_speed, horizon)


def default_max_time(road: Road, params: VehicleParams) -> float:
    """s: a drive's time limit (a 10 %-of-max-speed crawl of the road three times over, plus 20 s)."""
    return 20.0 + 3.0 * road.length / max(0.1 * params.max_speed, 1e-3)


SteerHook = Callable[[float, float], float]  # (t s, expert's steering command rad) -> the command applied


def run_episode(
    world: World,
    dt: float = 0.02,
    max_time: float | None = None,
    config: ExpertConfig | None = None,
    steer_hook: SteerHook | None = None,
    expert: Expert | None = None,
) -> Episode:
    """Drive the expert from the start of the road until goal, stop, crash or timeout. `steer_hook`
    sees each steering command the expert gives and returns the one to actuate (noise injection).
    `expert`: a driver built for `world` (e.g. the camera-limited one) instead of the privileged
    expert of `config`."""
    p = world.params
    road = world.road
    if expert is None:
        expert = Expert(world, config or ExpertConfig())
    elif expert.world is not world:
        raise ValueError("the expert was built for another world")
    plant = Plant(p, road.start_pose())
    lag = ActuatorLag(p)
    if max_time is None:
        max_time = default_max_time(road, p)
    rows: list[tuple[float, float, float, float, float, float, float]] = []
    speed_cmds: list[float] = []
    s = 0.0
    still = 0.0
    outcome = Outcome.TIMEOUT
    t = 0.0
    while t < max_time:
        pose = plant.pose
        s, judged = world.judge(*pose, t, s_hint=s)
        rows.append((t, *pose, lag.speed, lag.steer, s))
        if judged is not Outcome.RUNNING:
            outcome = judged
            break
        steer_cmd, speed_cmd = expert.act(pose, lag.speed, t, s)
        speed_cmds.append(speed_cmd)
        if steer_hook is not None:
            steer_cmd = steer_hook(t, steer_cmd)
        still = still + dt if (expert.blocked and lag.speed < 0.01 * p.max_speed) else 0.0
        if still >= 1.0:
            outcome = Outcome.STOPPED
            break
        steer, speed = lag.update(steer_cmd, speed_cmd, dt)
        plant.step(steer, speed, dt)
        t += dt
    arr = np.array(rows, dtype=float)
    # a drive ended by the world (goal, crash) has no command at its last sample: the speed there
    cmds = np.array(speed_cmds + [float(arr[-1, 4])] * (len(arr) - len(speed_cmds)), dtype=float)
    return Episode(outcome, arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4], arr[:, 5], arr[:, 6], cmds)


def path_labels(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    heading: FloatArray,
    speed: FloatArray,
    max_speed: float,
    horizon: float = 3.0,
) -> tuple[FloatArray, FloatArray]:
    """The paper's labels (c, w) per sample; w = v / v_max.

    c is the curvature of the path driven over the next `horizon` s, from a polynomial
    (first-degree, least-squares) fit of the path's tangent angle against arc length:
    phi(s) = phi_0 + c s. On a constant-radius arc this is exactly 1/R whatever the angle swept;
    a quadratic fit y = a + b x + 0.5 c x^2 in the vehicle frame (the paper's road projection)
    over-bends by about theta^2 / 5 for a swept angle theta (12 % on a 100 m radius at 16 m/s),
    so it is not used for the label. Where the path ahead is too short (stopped, end of the
    log) c is 0. `heading` is accepted for symmetry with the odometry; the tangent comes from
    the path itself, so the body slip angle does not bias it."""
    n = len(t)
    c = np.zeros(n)
    ends = np.searchsorted(t, t + horizon, side="right")
    seg_dx, seg_dy = np.diff(x), np.diff(y)
    seg_len = np.hypot(seg_dx, seg_dy)
    tangent = np.unwrap(np.arctan2(seg_dy, seg_dx)) if n > 1 else np.zeros(0)
    arc = np.concatenate(([0.0], np.cumsum(seg_len)))
    for i in range(n):
        j = min(ends[i], n) - 1  # segments i .. j-1 lie within the horizon
        if j - i < 3:
            continue
        moving = seg_len[i:j] > 1e-6
        if moving.sum() < 3 or arc[j] - arc[i] < 1e-2:
            continue
        s_mid = 0.5 * (arc[i:j] + arc[i + 1 : j + 1]) - arc[i]
        slope, _ = np.polyfit(s_mid[moving], tangent[i:j][moving], 1)
        c[i] = slope
    w = np.clip(speed / max_speed, 0.0, 1.0)
    return c, w
