"""Q-learning of the route candidates' scores in closed loop (issue 19's "+ Q-learning").

Imitation teaches the Q layers the teacher's ranking of the route-relative candidates
(`candidate_scores`); here they learn from what the deployed controller's own choices led to. The
experience (`replay.eval.route_q`) is one transition per camera frame the network saw: its latent
(the augmented memory's summary, all the Q layers read), the candidate driven after it, the reward
until the next frame, and whether the episode ended there. The trunk stays frozen, so the latents
recorded while driving are the Q layers' inputs as they are (no frame is rendered again).

Values are in the teacher's score units (`SCORE_TEMPERATURE` times the logits, as the policy reads
them: a hit costs at least 1), and so are the rewards (`step_rewards`):

    r_t = (1 - gamma) * (progress_t - CLEARANCE * exp(-gap_t / CLEARANCE_SCALE) - DEVIATION * dev_t)
          + [end] (+1 at the goal or stopped before a block, -COLLISION, -OFF_ROAD)

progress_t the route's arc length gained over what top speed gains in a frame period (driving at top
speed forever is worth 1; the goal's +1 is that value, so arriving costs nothing), gap_t the car's
clearance to the nearest obstacle after the step (m), dev_t the driven candidate's target offset
over the largest (the teacher's terms, `candidate_scores`: the lane centre first where nothing is in
the way). Targets are n-step returns (`returns.n_step_targets`, gamma 0.98 at the network's 10 Hz:
a 5 s horizon, a sidestep's), the bootstrap the target network's value of the candidate driven
then (n-step SARSA: the values of the driven policy, improved on by the argmax; bootstrapping
from the best candidate instead let rarely driven ones drift up and take over, the maximum's
overestimation), the target network re-synced each iteration (fitted Q iteration). The
loss: a Huber TD loss on the driven candidate, plus `anchor_weight` times the mean square, over the
candidates, of how far their values relative to their mean at that state moved from the imitation
network's. Only the candidate driven gets a TD signal; the anchor keeps the rest ranked as the
teacher taught, while one candidate moving alone costs little (a mean over the K). A KL divergence
from imitation's softmax was the first choice: at the softmax temperature (0.1) it resisted any
change of ranking so hard that, on the tests' toy and at the same learning rate, a candidate seen to
crash 20 times stayed level with the one that drove on.
"""

from __future__ import annotations

import copy
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor

from perception.candidates import SCORE_TEMPERATURE
from perception.free_space import COLLISION, OFF_ROAD
from perception.lvd_net import LvdNet
from perception.train.candidate_scores import CLEARANCE, CLEARANCE_SCALE, DEVIATION
from perception.train.returns import n_step_targets
from vehicle.progress import Progress
from vehicle.sim.world import Outcome

FloatArray = NDArray[np.float64]
Report = Callable[[str], None]
ArrayLikeF = Sequence[float] | FloatArray

END_BONUS = 1.0  # score units at the goal or stopped before a block: top speed's value from there on
TERMINAL = {
    Outcome.GOAL: END_BONUS,
    Outcome.STOPPED: END_BONUS,
    Outcome.COLLISION: -COLLISION,
    Outcome.OFF_ROAD: -OFF_ROAD,
}  # the outcomes that end an episode, and their reward; a timeout is cut off, not ended (bootstrapped)
SHARD_GLOB = "route-q-*.npz"
# score units: a best candidate that imitation ranked this much below its own counts as a changed
# choice (the chooser's switch margin, `control.policies.candidate_choice`; nearer ties it keeps)
CHANGE_MARGIN = 0.05


@dataclass(frozen=True)
class RouteQSettings:
    gamma: float = 0.98  # per frame (10 Hz): a 5 s horizon
    n_step: int = 20  # frames summed before the bootstrap: 2 s
    iterations: int = 4  # target-network syncs (targets recomputed each)
    steps: int = 300  # gradient steps per iteration
    batch: int = 256
    lr: float = 1e-3  # Adam; the values are 0.1 x the logits (score units), so their steps are small
    anchor_weight: float = 1.0  # of the mean square change of the centred values (score units^2)
    val_fraction: float = 0.1  # of the episodes held out for the TD loss's validation
    seed: int = 0


@dataclass(frozen=True)
class Experience:
    """One episode's transitions as recorded: latent [T, reduced], action [T] (candidate index), and
    the reward's terms (`step_rewards`): progress [T], gap [T] m, deviation [T], and how it ended
    (an `Outcome` name). The rewards are made from them at training time, with its gamma."""

    latent: NDArray[np.float32]
    action: NDArray[np.int64]
    progress: FloatArray
    gap: FloatArray
    deviation: FloatArray
    outcome: str

    def __post_init__(self) -> None:
        t = self.action.shape[0]
        terms = (self.progress.shape, self.gap.shape, self.deviation.shape)
        if self.latent.ndim != 2 or self.latent.shape[0] != t or any(shape != (t,) for shape in terms):
            raise ValueError(
                f"experience arrays disagree: latent {self.latent.shape}, action {self.action.shape}, "
                f"progress, gap, deviation {terms}"
            )
        Outcome[self.outcome]  # KeyError for a name that is none

    def rewards(self, gamma: float) -> tuple[FloatArray, FloatArray]:
        """(reward [T], done [T]) of `step_rewards`."""
        return step_rewards(self.progress, self.gap, Outcome[self.outcome], gamma, self.deviation)


@dataclass(frozen=True)
class RouteQRound:
    iteration: int
    td_loss: float  # Huber, score units, on the training episodes
    val_td_loss: float  # the same on the held-out episodes
    anchor: float  # mean square change of the centred values, score units^2
    changed: float  # fraction of the recorded states whose best candidate imitation ranked CHANGE_MARGIN below its best
    wall_s: float


@dataclass
class RouteQResult:
    episodes: int
    transitions: int
    outcomes: dict[str, int]
    settings: RouteQSettings
    history: list[RouteQRound] = field(default_factory=list)  # iteration 0: imitation before any step
    wall_s: float = 0.0


def step_rewards(
    progress: ArrayLikeF, gaps: ArrayLikeF, outcome: Outcome, gamma: float, deviation: ArrayLikeF | None = None
) -> tuple[FloatArray, FloatArray]:
    """(rewards [T], done [T]) of an episode's T transitions (module docstring): `progress` [T] the
    arc length gained in each over top speed's gain in a frame period, `gaps` [T] m the clearance
    to the nearest obstacle after it (inf: none near), `deviation` [T] the driven candidate's
    |offset| over the largest (None: 0); `outcome` how the episode ended."""
    p = np.clip(np.asarray(progress, dtype=float), -1.0, 1.0)
    g = np.asarray(gaps, dtype=float)
    dev = np.zeros_like(p) if deviation is None else np.asarray(deviation, dtype=float)
    if not (p.shape == g.shape == dev.shape) or p.ndim != 1:
        raise ValueError(f"progress, gaps and deviation need one length, got {p.shape}, {g.shape} and {dev.shape}")
    clearance = CLEARANCE * np.exp(-np.maximum(g, 0.0) / CLEARANCE_SCALE)
    reward = (1.0 - gamma) * (p - clearance - DEVIATION * dev)
    done = np.zeros_like(reward)
    if outcome in TERMINAL and reward.size:
        reward[-1] += TERMINAL[outcome]
        done[-1] = 1.0
    return reward, done


def save_experience(path: Path, exp: Experience, **extra: float | str) -> None:
    """One episode's shard, with `extra` scalars (written beside, then renamed: never half a shard)."""
    tmp = path.with_suffix(".tmp.npz")
    arrays = {"latent": exp.latent, "action": exp.action, "progress": exp.progress, "gap": exp.gap}
    arrays["deviation"] = exp.deviation
    arrays.update({k: np.asarray(v) for k, v in {"outcome": exp.outcome, **extra}.items()})
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def load_experience(dirs: Sequence[Path]) -> list[Experience]:
    """Every episode shard in `dirs` (sorted by name); ValueError where there is none."""
    out: list[Experience] = []
    for d in dirs:
        for path in sorted(Path(d).glob(SHARD_GLOB)):
            if path.name.endswith(".tmp.npz"):
                continue
            with np.load(path) as z:
                out.append(
                    Experience(
                        z["latent"].astype(np.float32),
                        z["action"].astype(np.int64),
                        z["progress"].astype(float),
                        z["gap"].astype(float),
                        z["deviation"].astype(float),
                        str(z["outcome"]),
                    )
                )
    if not out:
        raise ValueError(f"no Q-learning experience ({SHARD_GLOB}) in {', '.join(map(str, dirs))}")
    return out


def _values(net: LvdNet, latent: Tensor, descriptors: Tensor) -> Tensor:
    """[B, K] in score units."""
    return SCORE_TEMPERATURE * net.route_values(latent, descriptors)


def _centred(values: Tensor) -> Tensor:
    """[B, K] values less their mean over the candidates (the softmax's ranking fixes no offset)."""
    return values - values.mean(dim=1, keepdim=True)


def _driven(values: Tensor, action: Tensor) -> Tensor:
    """[B] the values of the candidates driven, of [B, K] values."""
    return values.gather(1, action[:, None]).squeeze(1)


def _targets(target: LvdNet, episodes: Sequence[Experience], descriptors: Tensor, s: RouteQSettings) -> Tensor:
    """The n-step targets of every transition, episode after episode (one [N] tensor)."""
    parts = []
    with torch.no_grad():
        for ep in episodes:
            q = _values(target, torch.from_numpy(ep.latent), descriptors)
            v = _driven(q, torch.from_numpy(ep.action)).double().numpy()
            nxt = np.append(v[1:], v[-1])  # Q(s_{t+1}, a_{t+1}); the last (cut off) bootstraps from its own
            reward, done = ep.rewards(s.gamma)
            parts.append(n_step_targets(reward, done, nxt, s.gamma, s.n_step))
    return torch.from_numpy(np.concatenate(parts)).float() if parts else torch.zeros(0)


def _split(episodes: Sequence[Experience], s: RouteQSettings) -> tuple[list[Experience], list[Experience]]:
    rng = np.random.default_rng(s.seed)
    order = rng.permutation(len(episodes))
    n_val = round(s.val_fraction * len(episodes)) if len(episodes) > 1 else 0
    val = [episodes[i] for i in sorted(order[:n_val])]
    train = [episodes[i] for i in sorted(order[n_val:])]
    return train, val


@dataclass(frozen=True)
class _Part:
    """Episodes with their transitions stacked once: latent [N, reduced], action [N]."""

    episodes: list[Experience]
    latent: Tensor
    action: Tensor

    @classmethod
    def of(cls, episodes: list[Experience]) -> _Part:
        if not episodes:
            return cls(episodes, torch.zeros(0), torch.zeros(0, dtype=torch.int64))
        latent = torch.from_numpy(np.concatenate([e.latent for e in episodes]))
        return cls(episodes, latent, torch.from_numpy(np.concatenate([e.action for e in episodes])))


def train_route_q(
    net: LvdNet,
    episodes: Sequence[Experience],
    descriptors: FloatArray,
    settings: RouteQSettings | None = None,
    report: Report | None = None,
) -> RouteQResult:
    """Train `net`'s Q layers in place on `episodes` (module docstring); the rest of it stays as it is."""
    s = settings or RouteQSettings()
    t_all = time.perf_counter()
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    desc = torch.from_numpy(np.asarray(descriptors, dtype=np.float32))
    train_eps, val_eps = _split(episodes, s)
    if not train_eps:
        raise ValueError("no training episodes for the Q-learning")
    train, val = _Part.of(train_eps), _Part.of(val_eps)
    lat, act = train.latent, train.action
    k = desc.shape[0]
    if int(act.min()) < 0 or int(act.max()) >= k:
        raise ValueError(f"experience actions outside the {k} candidates")
    net.eval()  # no dropout or batch statistics: the latents are fixed inputs
    with torch.no_grad():
        prior = _centred(_values(net, lat, desc))  # the imitation network's values about their mean
        top0 = prior.max(dim=1).values
    layers = [net.q_latent, net.q_candidate, net.q_out]
    params = [p for layer in layers for p in layer.parameters()]
    opt = torch.optim.Adam(params, lr=s.lr)
    outcomes = dict(Counter(e.outcome for e in episodes))
    result = RouteQResult(len(episodes), int(sum(e.action.size for e in episodes)), outcomes, s)
    # iteration 0: imitation's own values against the targets its copy gives, which iteration 1 trains on
    targets = (_targets(net, train.episodes, desc, s), _targets(net, val.episodes, desc, s))
    t0 = time.perf_counter()
    with torch.no_grad():
        td0 = float(F.smooth_l1_loss(_driven(_values(net, lat, desc), act), targets[0]))
    result.history.append(_round(net, 0, train, val, targets[1], desc, (prior, top0), [td0], [0.0], t0))
    with Progress("route-q", s.iterations * s.steps, report=report) as progress:
        for it in range(1, s.iterations + 1):
            t0 = time.perf_counter()
            if it > 1:  # the target network re-synced: the targets made again from the values learnt so far
                target_net = copy.deepcopy(net)
                targets = (_targets(target_net, train.episodes, desc, s), _targets(target_net, val.episodes, desc, s))
            g = targets[0]
            tds, anchors = [], []
            for _ in range(s.steps):
                idx = torch.randint(0, lat.shape[0], (min(s.batch, lat.shape[0]),), generator=gen)
                values = _values(net, lat[idx], desc)
                td = F.smooth_l1_loss(_driven(values, act[idx]), g[idx])
                anchor = F.mse_loss(_centred(values), prior[idx])
                loss = td + s.anchor_weight * anchor
                opt.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                opt.step()
                tds.append(float(td.detach()))
                anchors.append(float(anchor.detach()))
                progress.advance()
            result.history.append(_round(net, it, train, val, targets[1], desc, (prior, top0), tds, anchors, t0))
            r = result.history[-1]
            progress.say(
                f"route-q iteration {it}/{s.iterations}: TD {r.td_loss:.4f} (held out {r.val_td_loss:.4f}), "
                f"anchor {r.anchor:.4f}, best candidate changed at {r.changed:.1%} of the states"
            )
    opt.zero_grad()  # the trained network carries no gradients
    result.wall_s = time.perf_counter() - t_all
    return result


def _round(
    net: LvdNet,
    it: int,
    train: _Part,
    val: _Part,
    val_targets: Tensor,
    desc: Tensor,
    imitation: tuple[Tensor, Tensor],
    tds: Sequence[float],
    anchors: Sequence[float],
    t0: float,
) -> RouteQRound:
    with torch.no_grad():
        prior, top0 = imitation
        best = net.route_values(train.latent, desc).argmax(dim=1, keepdim=True)
        changed = float((prior.gather(1, best).squeeze(1) < top0 - CHANGE_MARGIN).float().mean())
        val_td = math.nan
        if val.episodes:
            val_td = float(F.smooth_l1_loss(_driven(_values(net, val.latent, desc), val.action), val_targets))
    return RouteQRound(it, float(np.mean(tds)), val_td, float(np.mean(anchors)), changed, time.perf_counter() - t0)


__all__ = [
    "END_BONUS",
    "SHARD_GLOB",
    "TERMINAL",
    "Experience",
    "RouteQResult",
    "RouteQRound",
    "RouteQSettings",
    "load_experience",
    "save_experience",
    "step_rewards",
    "train_route_q",
]
