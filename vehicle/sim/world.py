"""The world around the road: static and dynamic obstacles, seeded placement, collision, off-road
and goal checks.

Seed split: seeds 0 .. VALIDATION_SEED_START - 1 are training seeds; seeds VALIDATION_SEED_START
(900_000) .. EVAL_SEED_START - 1 are validation worlds, for choosing among variants and checkpoints
without looking at the evaluation worlds; seeds >= EVAL_SEED_START (1_000_000) are evaluation-only
(Table I). Neither held-out set may be used to record training data.
`seed_split(seed)` says which set a seed belongs to; `training_seeds(n)` / `evaluation_seeds(n)`
hand out the first n of each set.

Obstacles are oriented boxes on the ground (centre, heading, length, width, height). A static
obstacle is `blocking` when it leaves no gap the vehicle can pass through (the right answer is
stopping before it); other static obstacles can be sidestepped. Dynamic obstacles are other
vehicles driving along the road at a fixed lateral offset and their own constant speed; they leave
the world at the end of the road.

A trial's outcome (`Outcome`) says whether it crashed or reached its goal; its `Cause` says why it
ended (which kind of obstacle was hit, a stall, a minimum-risk stop, ...), and `World.collision`
names the obstacle hit (`Collision`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vehicle.params import VehicleParams
from vehicle.sim.routes import Road

FloatArray = NDArray[np.float64]

EVAL_SEED_START = 1_000_000
# the validation worlds: no training set draws from here (the dataset from 0, the DAgger rounds from
# 500_000 and 600_000, 10_000 a round), so a variant chosen on them has not seen them in training
VALIDATION_SEED_START = 900_000


class SeedSet(enum.Enum):
    TRAINING = "training"
    VALIDATION = "validation"
    EVALUATION = "evaluation"


def seed_split(seed: int) -> SeedSet:
    """Which set a seed belongs to (negative seeds are invalid)."""
    if seed < 0:
        raise ValueError("seeds are non-negative")
    if seed >= EVAL_SEED_START:
        return SeedSet.EVALUATION
    return SeedSet.VALIDATION if seed >= VALIDATION_SEED_START else SeedSet.TRAINING


def training_seeds(n: int, start: int = 0) -> list[int]:
    if start + n > VALIDATION_SEED_START:
        raise ValueError("that many training seeds would reach into the validation seeds")
    return list(range(start, start + n))


def validation_seeds(n: int, start: int = 0) -> list[int]:
    if start < 0 or VALIDATION_SEED_START + start + n > EVAL_SEED_START:
        raise ValueError("that many validation seeds would reach into the evaluation seeds")
    return list(range(VALIDATION_SEED_START + start, VALIDATION_SEED_START + start + n))


def evaluation_seeds(n: int, start: int = 0) -> list[int]:
    return list(range(EVAL_SEED_START + start, EVAL_SEED_START + start + n))


@dataclass(frozen=True)
class Box:
    """An oriented box standing on the ground plane."""

    x: float
    y: float
    heading: float
    length: float
    width: float
    height: float

    def corners(self) -> FloatArray:
        """[4, 2] footprint corners, counter-clockwise from front-left."""
        return box_corners(self.x, self.y, self.heading, self.length, self.width)


def box_corners(x: float, y: float, heading: float, length: float, width: float) -> FloatArray:
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    out: FloatArray = local @ rot.T + np.array([x, y])
    return out


def boxes_overlap(a: FloatArray, b: FloatArray) -> bool:
    """Separating-axis test of two convex quads given as [4, 2] corners."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack((-edges[:, 1], edges[:, 0]), axis=-1)
        pa = a @ normals.T
        pb = b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


@dataclass(frozen=True)
class StaticObstacle:
    box: Box
    s: float  # arc length of its centre along the road, m
    lateral: float  # signed offset of its centre, m
    blocking: bool  # no passable gap: stop before it


@dataclass(frozen=True)
class Sidestep:
    """A lateral manoeuvre around an obstacle: hold `offset` over [s_lo, s_hi], cosine ramps of
    `ramp` metres either side."""

    s_lo: float
    s_hi: float
    offset: float
    ramp: float

    def weight(self, s: float) -> float:
        w = min((s - (self.s_lo - self.ramp)) / self.ramp, ((self.s_hi + self.ramp) - s) / self.ramp)
        w = min(1.0, max(0.0, w))
        return 0.5 - 0.5 * math.cos(math.pi * w)


@dataclass(frozen=True)
class DynamicObstacle:
    """Another vehicle driving along the road at its own constant speed from s0, at a lateral
    offset that sidesteps the passable static obstacles (`sidesteps`); with `stop_s` it brakes at
    `decel` to a stop there (before a blocking obstacle). It leaves the world at the road's end."""

    s0: float
    lateral: float
    speed_mps: float
    length: float
    width: float
    height: float
    sidesteps: tuple[Sidestep, ...] = ()
    stop_s: float | None = None
    decel: float = 2.0

    def _brake_start(self) -> tuple[float, float]:
        """(time braking starts, braking distance)."""
        assert self.stop_s is not None
        dist = self.speed_mps**2 / (2 * self.decel)
        return max(0.0, (self.stop_s - dist - self.s0) / max(self.speed_mps, 1e-9)), dist

    def s_at(self, t: float) -> float:
        free = self.s0 + self.speed_mps * t
        if self.stop_s is None or self.s0 >= self.stop_s:
            return free if self.stop_s is None else self.s0
        t_b, dist = self._brake_start()
        if t <= t_b:
            return free
        tau = min(t - t_b, self.speed_mps / self.decel)
        return min(self.stop_s, self.stop_s - dist + self.speed_mps * tau - 0.5 * self.decel * tau * tau)

    def speed_at(self, t: float) -> float:
        if self.stop_s is None:
            return self.speed_mps
        if self.s0 >= self.stop_s:
            return 0.0
        t_b, _ = self._brake_start()
        return self.speed_mps if t <= t_b else max(0.0, self.speed_mps - self.decel * (t - t_b))

    def lateral_at(self, s: float) -> float:
        d = self.lateral
        for step in self.sidesteps:
            contrib = step.weight(s) * (step.offset - self.lateral)
            if abs(contrib) > abs(d - self.lateral):
                d = self.lateral + contrib
        return d

    def active(self, road: Road, t: float) -> bool:
        return self.s_at(t) <= road.length

    def box_on(self, road: Road, t: float) -> Box:
        s = self.s_at(t)
        d = self.lateral_at(s)
        pose = road.pose_at(s, d)
        slope = (self.lateral_at(s + 0.5) - self.lateral_at(s - 0.5)) / 1.0
        return Box(
            float(pose[0]), float(pose[1]), float(pose[2]) + math.atan(slope), self.length, self.width, self.height
        )


class Outcome(enum.Enum):
    RUNNING = "running"
    GOAL = "goal"
    STOPPED = "stopped"  # stopped before a blocking obstacle: the right answer
    COLLISION = "collision"
    OFF_ROAD = "off-road"
    TIMEOUT = "timeout"


class Cause(enum.Enum):
    """Why a trial ended: its outcome, refined (the per-cause table of the evaluation report)."""

    GOAL = "goal"
    STOPPED_BEFORE_BLOCK = "stopped before a block"  # Outcome.STOPPED
    COLLISION_STATIC = "collision: static obstacle"  # a passable one
    COLLISION_BLOCKING = "collision: blocking obstacle"
    COLLISION_MOVING = "collision: moving obstacle"
    COLLISION = "collision"  # the obstacle was not identified (a record without the detail)
    OFF_ROAD = "off-road"
    STALL = "stall"  # standing still with nothing blocking
    SAFE_STOP = "minimum-risk stop"  # standing still after the safety envelope's minimum-risk stop
    TIMEOUT = "timeout"  # still driving at the time limit


CRASH_CAUSES = frozenset(
    {Cause.COLLISION_STATIC, Cause.COLLISION_BLOCKING, Cause.COLLISION_MOVING, Cause.COLLISION, Cause.OFF_ROAD}
)


def default_cause(outcome: Outcome) -> Cause:
    """The cause an outcome implies when nothing more is known (TIMEOUT: still driving)."""
    return {
        Outcome.GOAL: Cause.GOAL,
        Outcome.STOPPED: Cause.STOPPED_BEFORE_BLOCK,
        Outcome.COLLISION: Cause.COLLISION,
        Outcome.OFF_ROAD: Cause.OFF_ROAD,
    }.get(Outcome(outcome), Cause.TIMEOUT)


@dataclass(frozen=True)
class Collision:
    """The obstacle a footprint overlaps: its kind, its index in `World.static` (static, blocking)
    or `World.dynamic` (moving), its box centre (m) and arc length along the road (m) at time t (s)."""

    kind: str  # "static" | "blocking" | "moving"
    index: int
    x: float
    y: float
    s: float
    t: float

    @property
    def cause(self) -> Cause:
        return {"blocking": Cause.COLLISION_BLOCKING, "moving": Cause.COLLISION_MOVING}.get(
            self.kind, Cause.COLLISION_STATIC
        )


@dataclass(frozen=True)
class WorldConfig:
    """How many obstacles and how big, relative to the vehicle."""

    static_per_100m: float = 1.2  # per 100 vehicle lengths of road when the vehicle is 1 m long
    max_static: int = 4
    blocking_probability: float = 0.2
    max_dynamic: int = 2
    dynamic_probability: float = 0.5
    start_clear: float = 12.0  # vehicle lengths of free road after the start
    goal_clear: float = 6.0  # vehicle lengths of free road before the goal
    spacing: float = 14.0  # vehicle lengths between static obstacles (sidestep and return)


@dataclass
class World:
    road: Road
    params: VehicleParams
    seed: int
    static: list[StaticObstacle] = field(default_factory=list)
    dynamic: list[DynamicObstacle] = field(default_factory=list)
    goal_tolerance: float = 0.0  # m; 0 -> one vehicle length

    def __post_init__(self) -> None:
        if self.goal_tolerance <= 0.0:
            self.goal_tolerance = self.params.length

    def boxes(self, t: float) -> list[Box]:
        """Every obstacle's box at time t."""
        out = [o.box for o in self.static]
        out += [d.box_on(self.road, t) for d in self.dynamic if d.active(self.road, t)]
        return out

    def footprint(self, x: float, y: float, heading: float) -> FloatArray:
        return box_corners(x, y, heading, self.params.length, self.params.width)

    def collides(self, x: float, y: float, heading: float, t: float) -> bool:
        """The vehicle footprint overlaps an obstacle box."""
        return self.collision(x, y, heading, t) is not None

    def collision(self, x: float, y: float, heading: float, t: float) -> Collision | None:
        """The first obstacle (static ones first, then the moving ones, as `boxes`) the vehicle
        footprint overlaps at time t, or None."""
        me = self.footprint(x, y, heading)
        reach = math.hypot(self.params.length, self.params.width)
        candidates = [("blocking" if o.blocking else "static", i, o.box, o.s) for i, o in enumerate(self.static)]
        candidates += [
            ("moving", i, d.box_on(self.road, t), d.s_at(t))
            for i, d in enumerate(self.dynamic)
            if d.active(self.road, t)
        ]
        for kind, index, box, s in candidates:
            if math.hypot(box.x - x, box.y - y) > 0.5 * (reach + math.hypot(box.length, box.width)):
                continue
            if boxes_overlap(me, box.corners()):
                return Collision(kind, index, box.x, box.y, float(s), t)
        return None

    def off_road(self, x: float, y: float, heading: float, s_hint: float | None = None) -> bool:
        """A footprint corner lies beyond the road edge."""
        return self.locate(x, y, heading, s_hint)[1]

    def locate(self, x: float, y: float, heading: float, s_hint: float | None = None) -> tuple[float, bool]:
        """(arc length of the centre of mass, off-road?) in one projection; with `s_hint` the
        search stays within a few vehicle lengths of it (continuous s along loops)."""
        c = self.footprint(x, y, heading)
        px = np.append(c[:, 0], x)
        py = np.append(c[:, 1], y)
        proj = self.road.project(px, py, s_hint=s_hint, window=4 * self.params.length)
        s = proj.s[:4]
        half = 0.5 * self.road.width_at(s)
        beyond_ends = (s <= 0.0) | (s >= self.road.length)
        return float(proj.s[4]), bool(np.any((np.abs(proj.lateral[:4]) > half) & ~beyond_ends))

    def at_goal(self, s: float) -> bool:
        return s >= self.road.length - self.goal_tolerance

    def judge(self, x: float, y: float, heading: float, t: float, s_hint: float | None = None) -> tuple[float, Outcome]:
        """(arc length, COLLISION / OFF_ROAD / GOAL, or RUNNING) of a pose at time t."""
        s, off = self.locate(x, y, heading, s_hint)
        if self.collides(x, y, heading, t):
            return s, Outcome.COLLISION
        if off:
            return s, Outcome.OFF_ROAD
        if self.at_goal(s):
            return s, Outcome.GOAL
        return s, Outcome.RUNNING


def _rng_for(road: Road, seed: int) -> np.random.Generator:
    tag = sum(ord(ch) * 31**i for i, ch in enumerate(road.name)) % (2**32)
    return np.random.default_rng([seed, tag])


def make_world(road: Road, params: VehicleParams, seed: int, config: WorldConfig | None = None) -> World:
    """Seeded obstacle placement on `road` for `params`' vehicle (same seed -> same world)."""
    seed_split(seed)
    cfg = config or WorldConfig()
    rng = _rng_for(road, seed)
    scale = params.length
    world = World(road, params, seed)
    lo = cfg.start_clear * scale
    hi = road.length - cfg.goal_clear * scale
    if hi <= lo:
        return world
    n_static = min(cfg.max_static, int(rng.poisson(cfg.static_per_100m * (hi - lo) / (100 * scale)) + 1))
    blocking = rng.random() < cfg.blocking_probability
    span = cfg.spacing * scale
    slots = int((hi - lo) // span)
    n_static = min(n_static, slots)
    chosen = np.sort(rng.choice(slots, size=n_static, replace=False)) if n_static > 0 else np.array([], dtype=int)
    block_index = int(rng.integers(n_static)) if blocking and n_static > 0 else -1
    margin = 0.5 * params.width  # obstacles leave a gap of vehicle width + 2 * margin at least
    for k, slot in enumerate(chosen):
        s = float(lo + (slot + rng.uniform(0.3, 0.7)) * span)
        widths = road.width_at(np.linspace(s - span / 2, s + span / 2, 9))
        w_road = float(np.min(widths))
        length = scale * rng.uniform(0.3, 1.0)
        height = scale * rng.uniform(0.2, 0.5)
        if k == block_index:
            width = float(np.max(widths)) + 0.2 * scale
            lateral = 0.0
            is_blocking = True
        else:
            gap_needed = params.width + 2 * margin
            width_max = w_road - gap_needed - 0.1 * scale
            if width_max < 0.15 * scale:
                continue  # no room for a passable obstacle here
            width = rng.uniform(0.15 * scale, min(width_max, 0.5 * w_road))
            side = 1.0 if rng.random() < 0.5 else -1.0
            # Inner face d_lo (for a left-side obstacle) leaves gap_needed between it and the far edge.
            d_lo = rng.uniform(gap_needed - 0.5 * w_road + 0.05 * scale, 0.5 * w_road - width)
            lateral = side * (d_lo + 0.5 * width)
            is_blocking = False
        pose = road.pose_at(s, lateral)
        yaw = float(pose[2]) + rng.uniform(-0.15, 0.15) * (0.0 if is_blocking else 1.0)
        world.static.append(
            StaticObstacle(Box(float(pose[0]), float(pose[1]), yaw, length, width, height), s, lateral, is_blocking)
        )
    # Other vehicles: same direction, slower than the limit, sidestepping the passable obstacles
    # through the middle of the gap and stopping before a blocking one.
    ramp = 4.0 * scale
    steps: list[Sidestep] = []
    stop_at: float | None = None
    for ob in world.static:
        c = ob.box.corners()
        proj = road.project(c[:, 0], c[:, 1], s_hint=ob.s, window=4 * scale)
        s_lo, s_hi = float(proj.s.min()), float(proj.s.max())
        if ob.blocking:
            stop_at = s_lo - scale if stop_at is None else min(stop_at, s_lo - scale)
            continue
        half = 0.5 * float(road.width_at(ob.s))
        d_lo, d_hi = float(proj.lateral.min()), float(proj.lateral.max())
        offset = 0.5 * (-half + d_lo) if d_lo + half > half - d_hi else 0.5 * (d_hi + half)
        steps.append(Sidestep(s_lo - 1.5 * scale, s_hi + scale, offset, ramp))
    for _ in range(cfg.max_dynamic):
        if rng.random() >= cfg.dynamic_probability:
            continue
        s0 = float(lo + rng.uniform(0.0, 0.5) * (hi - lo))
        speed = road.speed_limit * rng.uniform(0.3, 0.7)
        stop = None if stop_at is None else stop_at - 0.5 * params.length
        if stop is not None and s0 + params.length > stop:
            continue  # would start on top of the blocking obstacle
        world.dynamic.append(
            DynamicObstacle(
                s0,
                0.0,
                float(speed),
                params.length,
                params.width,
                0.3 * params.length,
                tuple(steps),
                stop,
                decel=0.5 * params.max_decel,
            )
        )
    return world
