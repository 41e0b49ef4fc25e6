"""The route candidates' closed-loop Q-learning: its rewards in score units, and on a toy experience
with a known answer the candidate that crashed falls below the one that drove on, while the
candidates nobody tried keep imitation's ranking."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.candidates import SCORE_TEMPERATURE, CandidateSettings, candidate_descriptors
from perception.lvd_net import LvdNet
from perception.train.candidate_scores import CLEARANCE, COLLISION, DEVIATION
from perception.train.route_q import (
    END_BONUS,
    Experience,
    RouteQSettings,
    load_experience,
    save_experience,
    step_rewards,
    train_route_q,
)
from tests.perception.train.tiny import tiny_config
from vehicle.sim.world import Outcome

GAMMA = 0.98


def test_top_speed_for_ever_is_worth_one_and_a_crash_costs_a_hit() -> None:
    n = 2000
    reward, done = step_rewards(np.ones(n), np.full(n, np.inf), Outcome.TIMEOUT, GAMMA)
    assert not done.any()  # a timeout is cut off, not ended: its last value is bootstrapped
    assert float(reward @ GAMMA ** np.arange(n)) == pytest.approx(1.0, abs=1e-6)
    reward, done = step_rewards(np.zeros(3), [np.inf, 0.0, np.inf], Outcome.COLLISION, GAMMA)
    assert done.tolist() == [0.0, 0.0, 1.0] and reward[-1] == pytest.approx(-COLLISION)
    assert reward[1] == pytest.approx(-(1 - GAMMA) * CLEARANCE)  # touching: the full clearance penalty
    reward, done = step_rewards(np.zeros(2), np.full(2, np.inf), Outcome.STOPPED, GAMMA)
    assert done[-1] == 1.0 and reward[-1] == pytest.approx(END_BONUS)  # stopped before the block: as the goal
    reward, _ = step_rewards(np.ones(2), np.full(2, np.inf), Outcome.TIMEOUT, GAMMA, [0.0, 1.0])
    assert reward[0] - reward[1] == pytest.approx((1 - GAMMA) * DEVIATION)  # the widest offset costs the most
    with pytest.raises(ValueError, match="one length"):
        step_rewards(np.zeros(2), np.zeros(3), Outcome.GOAL, GAMMA)


def _toy(net: LvdNet, desc: torch.Tensor) -> tuple[list[Experience], np.ndarray, int, int]:
    """State A: its imitation favourite crashed at once (20 times), its runner-up drove on at top
    speed (20 times). Returns the episodes, A's latent and the two candidates."""
    rng = np.random.default_rng(0)
    reduced = net.config.reduced
    a = np.abs(rng.normal(size=reduced)).astype(np.float32)  # the latents are ReLU outputs
    with torch.no_grad():
        order = np.argsort(-net.route_values(torch.from_numpy(a)[None], desc)[0].numpy())
    crashed, drove = int(order[0]), int(order[1])
    episodes = []
    one, none = np.zeros(1), np.full(1, np.inf)
    for k in range(20):
        episodes.append(Experience(a[None], np.array([crashed]), one, none, one, "COLLISION"))
        road = np.abs(rng.normal(size=(30, reduced))).astype(np.float32)
        latent = np.concatenate([a[None], road])
        action = np.array([drove] + [int(order[k % 3])] * 30)
        episodes.append(Experience(latent, action, np.ones(31), np.full(31, np.inf), np.zeros(31), "GOAL"))
    return episodes, a, crashed, drove


def test_the_candidate_that_crashed_falls_below_the_one_that_drove_on() -> None:
    torch.manual_seed(0)
    net = LvdNet(tiny_config()).eval()
    desc_np = candidate_descriptors(CandidateSettings())
    desc = torch.from_numpy(desc_np).float()
    episodes, a, crashed, drove = _toy(net, desc)
    with torch.no_grad():
        before = SCORE_TEMPERATURE * net.route_values(torch.from_numpy(a)[None], desc)[0].numpy()
    trunk = {k: v.clone() for k, v in net.state_dict().items() if not k.startswith("q_")}
    result = train_route_q(net, episodes, desc_np, RouteQSettings(iterations=3, steps=300, batch=64, lr=1e-2))
    with torch.no_grad():
        after = SCORE_TEMPERATURE * net.route_values(torch.from_numpy(a)[None], desc)[0].numpy()
    assert before[crashed] > before[drove]
    # the crash's return is -2, driving on's about +1: the gap must show, in score units
    assert after[drove] - after[crashed] > 1.0
    assert result.episodes == 40 and result.outcomes == {"COLLISION": 20, "GOAL": 20}
    first, *_, last = result.history  # iteration 0 is imitation's own fit, before any step
    assert [r.iteration for r in result.history] == [0, 1, 2, 3] and last.td_loss < 0.1 * first.td_loss
    assert last.val_td_loss < 0.1 * first.val_td_loss  # 4 of the 40 episodes held out
    # the candidates nobody tried at A stay about where imitation put them (the anchor), relative to
    # their mean: they move a few hundredths where the crash moved more than one
    untried = [k for k in range(desc_np.shape[0]) if k not in (crashed, drove)]
    moved = (after - after.mean()) - (before - before.mean())
    assert moved[crashed] < -1.0 and float(np.median(np.abs(moved[untried]))) < 0.1
    assert all(torch.equal(net.state_dict()[k], v) for k, v in trunk.items())  # only the Q layers train


def test_experience_shards_round_trip_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    three = np.zeros(3)
    exp = Experience(np.zeros((3, 4), np.float32), np.array([0, 1, 2]), np.ones(3), three, three, "GOAL")
    save_experience(tmp_path / "route-q-0000-straight-1.npz", exp, explored=1)
    (back,) = load_experience([tmp_path])
    assert back.outcome == "GOAL" and back.action.tolist() == [0, 1, 2] and back.latent.shape == (3, 4)
    reward, done = back.rewards(GAMMA)  # made from the recorded terms, with the training's gamma
    assert done.tolist() == [0.0, 0.0, 1.0] and reward[-1] > END_BONUS
    with pytest.raises(ValueError, match="no Q-learning experience"):
        load_experience([tmp_path / "empty"])
    with pytest.raises(ValueError, match="disagree"):
        Experience(np.zeros((2, 4), np.float32), np.array([0, 1, 2]), three, three, three, "GOAL")
    with pytest.raises(KeyError):
        Experience(np.zeros((3, 4), np.float32), np.array([0, 1, 2]), three, three, three, "crashed")
    bad = Experience(np.zeros((1, 32), np.float32), np.array([999]), np.zeros(1), np.ones(1), np.zeros(1), "GOAL")
    with pytest.raises(ValueError, match="outside"):
        train_route_q(LvdNet(tiny_config()), [bad, bad], candidate_descriptors(), RouteQSettings(steps=1))
