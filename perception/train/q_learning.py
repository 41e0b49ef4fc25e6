"""Deep Q-learning of the LVD network's candidate choice, in closed loop in the simulator.

The paper's Q*(s, z_d): a value over the discrete set of desired trajectories around the current
estimate, i.e. the (c, w) candidates of `perception.geometry.candidate_set` (the config's grid),
given the augmented memory (the network's latent). Each step at the camera rate:

    render -> encode (frozen CNN) -> memory -> latent, (c_hat, w_hat) -> candidates around them
    -> epsilon-greedy argmax Q -> desired path (perception.geometry.desired_path, world frame)
    -> tracker (an injected `Tracker`, e.g. the MPC) -> actuator lag -> plant -> World.judge

Reward per step: progress along the route (delta s over the distance at top speed in one step),
minus `deviation_weight` times the distance to the expert's (the "human") driven path in vehicle
widths (capped at 2), a penalty and the end of the episode on collision or leaving the road, a
bonus at the goal. DQN with a replay buffer and a target network (synced every `target_sync`
updates); Huber TD loss. The trunk (CNN, LSTMs, heads) stays as imitation left it: only the Q head
is trained, so (c_hat, w_hat) and the candidate grid do not drift, and the replay buffer stores the
latent vectors instead of frames.

`choose` is the policy's use of it: the argmax-Q candidate around the estimate.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from torch import Tensor

from perception.frames import preprocess
from perception.geometry import candidate_set, desired_path, to_world
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.memory import AugmentedMemory
from perception.train.candidate_scores import route_waypoints
from perception.train.checkpoint import write_checkpoint
from vehicle.params import VehicleParams
from vehicle.progress import Progress
from vehicle.sim.expert import run_episode
from vehicle.sim.plant import ActuatorLag, Plant
from vehicle.sim.render import make_camera
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import Outcome, make_world

FloatArray = NDArray[np.float64]
Report = Callable[[str], None]
Pose = tuple[float, float, float]


class Tracker(Protocol):
    """Follows a desired path: the controller below the vision network (the MPC in LVD-NMPC)."""

    def reset(self, speed: float) -> None: ...

    def command(self, pose: Pose, speed: float, desired_world: FloatArray, target_speed: float) -> tuple[float, float]:
        """(front-wheel angle command, rad; speed command, m/s) to follow `desired_world` [n, 3]
        (x, y, heading: the states at t + dt .. t + n dt, dt = DESIRED_HORIZON / n) at target_speed."""
        ...


TrackerFactory = Callable[[VehicleParams], Tracker]
DESIRED_HORIZON = 3.0  # s, desired path length in time (tau_o, the MPC's N dt)
DESIRED_POINTS = 30


@dataclass(frozen=True)
class QSettings:
    steps: int = 1500  # closed-loop environment steps (camera frames)
    camera_hz: float = 10.0  # must match the dataset's (the memory's frame rate)
    substep: float = 0.02  # s, plant / actuator step
    gamma: float = 0.9
    lr: float = 1e-3
    batch: int = 64
    buffer: int = 20000
    warmup: int = 128  # transitions before the first update
    updates_per_step: int = 1
    target_sync: int = 100  # updates between target syncs
    eps_start: float = 0.5
    eps_end: float = 0.05
    eps_steps: int = 1000  # linear decay
    episode_time: float = 25.0  # s of simulated time per training episode at most
    progress_weight: float = 1.0
    deviation_weight: float = 0.3
    crash_penalty: float = 5.0
    goal_bonus: float = 2.0
    seed: int = 0
    log_every: int = 100
    threads: int = 1  # batch-1 inference: a second thread measured 5x slower on the shared 2 cores


@dataclass(frozen=True)
class Choice:
    c: float
    w: float
    c_hat: float
    w_hat: float
    index: int
    candidates: FloatArray  # [M, 2]
    q: FloatArray  # [M]


def candidates_for(config: LvdNetConfig, c: float, w: float) -> FloatArray:
    """The config's candidate grid around (c, w) (the same call as LvdPerception.candidates)."""
    return candidate_set(c, w, config.cand_n_c, config.cand_n_w, config.cand_dc, config.cand_dw, config.c_scale)


def choose(net: LvdNet, frame_part: Tensor, states: Tensor, reference: Tensor, use_q: bool = True) -> Choice:
    """The policy's (c, w): the argmax-Q candidate around the network's estimate (use_q=False: the
    estimate itself). Inputs as the live memory holds them (batch of one): per-frame
    `LvdNet.frame_projection` outputs [1, T, latent], states, reference (what LvdPerception caches;
    `LvdPerception.candidates` gives the same argmax)."""
    with torch.inference_mode():
        latent = net.latent_projected(frame_part, states, reference)
        c_hat, w_hat = (float(v) for v in net.heads(latent)[0])
        cands = candidates_for(net.config, c_hat, w_hat)
        q = net.q_values(latent, torch.from_numpy(cands.astype(np.float32)).unsqueeze(0))[0].numpy().astype(float)
    if not use_q:
        return Choice(c_hat, w_hat, c_hat, w_hat, -1, cands, q)
    k = int(np.argmax(q))
    return Choice(float(cands[k, 0]), float(cands[k, 1]), c_hat, w_hat, k, cands, q)


def desired_world(c: float, w: float, params: VehicleParams, pose: Pose) -> FloatArray:
    """[n, 3] world-frame desired states of (c, w) from `pose` (the path the tracker follows)."""
    return to_world(desired_path(c, w, params.max_speed, DESIRED_HORIZON, DESIRED_POINTS), pose)


@dataclass
class Observation:
    latent: Tensor  # [reduced]
    c_hat: float
    w_hat: float
    candidates: FloatArray  # [M, 2]


class ClosedLoop:
    """One simulated episode driven through the network's (c, w) choices and a tracker."""

    def __init__(
        self, net: LvdNet, route: str, seed: int, tracker: Tracker, settings: QSettings, max_time: float | None = None
    ) -> None:
        self.net = net
        self.settings = settings
        self.route = route
        self.seed = seed
        self.params = params_for(route)
        p = self.params
        self.road = road(route)
        self.world = make_world(self.road, p, seed)
        # the expert's path for the deviation penalty; with a time cap only as far as it can matter
        expert = run_episode(self.world, max_time=None if max_time is None else max_time + 2.0)
        self.expert_outcome = expert.outcome
        self.expert_tree = cKDTree(np.stack((expert.x, expert.y), axis=-1))
        self.camera = make_camera(p, seed)
        self.route_xy = route_waypoints(self.road, p)
        self.plant = Plant(p, self.road.start_pose())
        self.lag = ActuatorLag(p)
        self.tracker = tracker
        tracker.reset(0.0)
        self.memory = AugmentedMemory(net.config, p.max_speed)
        self.t = 0.0
        self.s = 0.0
        self.frame = 0
        self.still = 0.0
        self.expert_time = float(expert.t[-1])
        self.max_time = max_time if max_time is not None else self.expert_time + 10.0
        self.outcome = Outcome.RUNNING
        self.deviation_sum = 0.0
        self.steps = 0

    def observe(self) -> Observation:
        pose = self.plant.pose
        rgb = self.camera.render_world(self.world, pose, self.t, self.frame)
        self.frame += 1
        with torch.inference_mode():
            # the live path's per-frame cache (LvdPerception.on_frame): the frame's projected features
            x = torch.from_numpy(preprocess(rgb, fovea=self.net.config.fovea)).unsqueeze(0)
            feats = self.net.frame_projection(self.net.encode_frames(x))[0]
            self.memory.push(self.t, feats, (*pose, self.lag.speed, self.lag.steer))
            latent = self.net.latent_projected(*self.memory.inputs(self.route_xy))
            c_hat, w_hat = (float(v) for v in self.net.heads(latent)[0])
        return Observation(latent[0, -1].clone(), c_hat, w_hat, candidates_for(self.net.config, c_hat, w_hat))

    def act(self, c: float, w: float) -> tuple[float, bool]:
        """Drive one camera period on (c, w): (reward, episode over)."""
        cfg = self.settings
        p = self.params
        pose = self.plant.pose
        steer_cmd, speed_cmd = self.tracker.command(pose, self.lag.speed, desired_world(c, w, p, pose), w * p.max_speed)
        s0 = self.s
        n_sub = max(1, round(1.0 / (cfg.camera_hz * cfg.substep)))
        outcome = Outcome.RUNNING
        for _ in range(n_sub):
            steer, speed = self.lag.update(steer_cmd, speed_cmd, cfg.substep)
            self.plant.step(steer, speed, cfg.substep)
            self.t += cfg.substep
            self.s, outcome = self.world.judge(*self.plant.pose, self.t, s_hint=self.s)
            if outcome is not Outcome.RUNNING:
                break
        self.steps += 1
        x, y, _ = self.plant.pose
        dev = float(self.expert_tree.query((x, y))[0]) / p.width
        self.deviation_sum += dev
        step_len = p.max_speed / cfg.camera_hz
        reward = cfg.progress_weight * (self.s - s0) / step_len - cfg.deviation_weight * min(dev, 2.0)
        self.still = self.still + 1.0 / cfg.camera_hz if self.lag.speed < 0.01 * p.max_speed else 0.0
        done = False
        if outcome in (Outcome.COLLISION, Outcome.OFF_ROAD):
            reward -= cfg.crash_penalty
            done = True
        elif outcome is Outcome.GOAL:
            reward += cfg.goal_bonus
            done = True
        elif self.still >= 3.0 and self.t > 3.0:
            outcome = Outcome.STOPPED  # standing still (before a blocking obstacle or not): over
            done = True
        elif self.t >= self.max_time:
            outcome = Outcome.TIMEOUT
            done = True
        if done:
            self.outcome = outcome
        return reward, done


@dataclass
class Replay:
    """A ring buffer of transitions (latent, candidates, action, reward, done, next latent, next candidates)."""

    capacity: int
    latent_dim: int
    n_candidates: int
    size: int = 0
    pos: int = 0
    arrays: dict[str, NDArray[Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c, d, m = self.capacity, self.latent_dim, self.n_candidates
        self.arrays = {
            "latent": np.zeros((c, d), np.float32),
            "cands": np.zeros((c, m, 2), np.float32),
            "action": np.zeros(c, np.int64),
            "reward": np.zeros(c, np.float32),
            "done": np.zeros(c, np.float32),
            "next_latent": np.zeros((c, d), np.float32),
            "next_cands": np.zeros((c, m, 2), np.float32),
        }

    def add(self, obs: Observation, action: int, reward: float, done: bool, nxt: Observation) -> None:
        a, i = self.arrays, self.pos
        a["latent"][i] = obs.latent.numpy()
        a["cands"][i] = obs.candidates
        a["action"][i] = action
        a["reward"][i] = reward
        a["done"][i] = float(done)
        a["next_latent"][i] = nxt.latent.numpy()
        a["next_cands"][i] = nxt.candidates
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch: int) -> dict[str, Tensor]:
        idx = rng.integers(0, self.size, batch)
        return {k: torch.from_numpy(v[idx]) for k, v in self.arrays.items()}


def q_parameters(net: LvdNet) -> list[torch.nn.Parameter]:
    """The Q head's parameters (the only ones Q-learning trains)."""
    return [p for name, p in net.named_parameters() if name.startswith("q_")]


def td_loss(net: LvdNet, target: LvdNet, batch: dict[str, Tensor], gamma: float) -> Tensor:
    q = net.q_values(batch["latent"], batch["cands"]).gather(1, batch["action"][:, None])[:, 0]
    with torch.no_grad():
        q_next = target.q_values(batch["next_latent"], batch["next_cands"]).max(dim=1).values
        y = batch["reward"] + gamma * (1.0 - batch["done"]) * q_next
    return F.huber_loss(q, y)


@dataclass
class QResult:
    losses: list[float] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    episode_outcomes: list[str] = field(default_factory=list)
    updates: int = 0
    target_syncs: int = 0
    buffer_size: int = 0
    env_steps: int = 0
    wall_s: float = 0.0


def train_q(
    net: LvdNet,
    routes: Sequence[str],
    seeds: Sequence[int],
    tracker_factory: TrackerFactory,
    settings: QSettings,
    *,
    report: Report | None = None,
) -> QResult:
    """Closed-loop DQN of the Q head over episodes cycling through (route, seed) pairs (training seeds)."""
    from perception.train.dataset import check_training_seed

    for s in seeds:
        check_training_seed(s)
    torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    net.eval()  # no dropout / batch-norm, but keep the trunk in inference behaviour
    for p in net.parameters():
        p.requires_grad_(False)
    params = q_parameters(net)
    for p in params:
        p.requires_grad_(True)
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(params, lr=settings.lr)
    replay = Replay(settings.buffer, net.config.reduced, net.config.n_candidates)
    result = QResult()
    jobs = [(r, s) for s in seeds for r in routes]
    jobs = [jobs[i] for i in rng.permutation(len(jobs))]  # a seeded mix of routes
    wall0 = time.perf_counter()
    episode = 0
    env: ClosedLoop | None = None
    obs: Observation | None = None
    ret = 0.0
    with Progress("qlearn", settings.steps, report=report) as progress:
        for step in range(settings.steps):
            if env is None or obs is None:
                route, seed = jobs[episode % len(jobs)]
                env = ClosedLoop(net, route, seed, tracker_factory(params_for(route)), settings, settings.episode_time)
                obs = env.observe()
                ret = 0.0
            eps = settings.eps_end + (settings.eps_start - settings.eps_end) * max(0.0, 1.0 - step / settings.eps_steps)
            if rng.random() < eps:
                action = int(rng.integers(0, len(obs.candidates)))
            else:
                with torch.no_grad():
                    q = net.q_values(obs.latent[None], torch.from_numpy(obs.candidates.astype(np.float32))[None])[0]
                action = int(torch.argmax(q))
            c, w = (float(v) for v in obs.candidates[action])
            reward, done = env.act(c, w)
            ret += reward
            nxt = obs if done else env.observe()
            replay.add(obs, action, reward, done, nxt)
            obs = nxt
            if done:
                result.episode_returns.append(ret)
                result.episode_outcomes.append(env.outcome.name)
                progress.say(
                    f"[qlearn episode {episode + 1}] {env.route} seed {env.seed}: {env.outcome.name} after "
                    f"{env.steps} steps, return {ret:.2f}"
                )
                episode += 1
                env, obs = None, None
            if replay.size >= settings.warmup:
                for _ in range(settings.updates_per_step):
                    loss = td_loss(net, target, replay.sample(rng, settings.batch), settings.gamma)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()  # type: ignore[no-untyped-call]
                    opt.step()
                    result.losses.append(float(loss.detach()))
                    result.updates += 1
                    if result.updates % settings.target_sync == 0:
                        target.load_state_dict(net.state_dict())
                        result.target_syncs += 1
            line = None
            if (step + 1) % settings.log_every == 0:
                rate = (time.perf_counter() - wall0) / (step + 1)
                recent = np.mean(result.losses[-settings.log_every :]) if result.losses else math.nan
                line = (
                    f"[qlearn step {step + 1}/{settings.steps}] eps {eps:.2f} buffer {replay.size} "
                    f"TD loss {recent:.4f}, ETA {rate * (settings.steps - step - 1):.0f} s"
                )
            progress.advance(line=line)
    for p in net.parameters():
        p.requires_grad_(True)
    result.buffer_size = replay.size
    result.env_steps = settings.steps
    result.wall_s = time.perf_counter() - wall0
    return result


@dataclass(frozen=True)
class EvalEpisode:
    route: str
    seed: int
    policy: str
    outcome: str
    progress: float  # fraction of the route driven
    mean_deviation: float  # vehicle widths from the expert's path
    sim_s: float


def run_policy(
    net: LvdNet,
    route: str,
    seed: int,
    tracker_factory: TrackerFactory,
    settings: QSettings,
    use_q: bool,
    max_time: float | None = None,
) -> EvalEpisode:
    """One greedy closed-loop episode (imitation estimate, or argmax Q around it); max_time None:
    the expert's time on that world + 10 s."""
    env = ClosedLoop(net, route, seed, tracker_factory(params_for(route)), settings, max_time)
    done = False
    while not done:
        obs = env.observe()
        if use_q:
            with torch.inference_mode():
                q = net.q_values(obs.latent[None], torch.from_numpy(obs.candidates.astype(np.float32))[None])[0]
            c, w = (float(v) for v in obs.candidates[int(torch.argmax(q))])
        else:
            c, w = obs.c_hat, obs.w_hat
        _, done = env.act(c, w)
    return EvalEpisode(
        route,
        seed,
        "imitation+Q" if use_q else "imitation",
        env.outcome.name,
        min(1.0, env.s / env.road.length),
        env.deviation_sum / max(env.steps, 1),
        env.t,
    )


def save_q_checkpoint(path: str | Path, net: LvdNet, result: QResult, settings: QSettings, init: str) -> None:
    write_checkpoint(
        Path(path),
        {
            "kind": "qlearn",
            "model": net.state_dict(),
            "config": net.config.to_dict(),
            "settings": asdict(settings),
            "init": init,
            "losses": result.losses,
            "episode_returns": result.episode_returns,
            "episode_outcomes": result.episode_outcomes,
            "updates": result.updates,
            "target_syncs": result.target_syncs,
        },
    )
