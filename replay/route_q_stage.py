"""`lvd train route-q` and `lvd train all --route-q-episodes`: the route candidates' closed-loop
Q-learning on a finished network (issue 19's "+ Q-learning").

The network drives `--episodes` training worlds exploring (`replay.eval.route_q`: the deployed
controller from an int8 weight file, as the daemon loads it), then its Q layers are trained on
what that led to (`perception.train.route_q`: n-step TD in the teacher's score units, an anchor
keeping the imitation ranking where nothing was tried), the rest of it unchanged. The experience
is kept in `<work>/experience` (an interrupted collection resumes there).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from bridge.cli.conventions import add_out, add_preset
from bridge.cli.train import say
from perception.candidates import CandidateSettings, candidate_descriptors, candidate_settings
from perception.lvd_net import LvdNet
from perception.train.dataset import vehicle_routes
from perception.train.route_q import RouteQResult, RouteQSettings, load_experience, train_route_q
from perception.weights import load_lvd, save_model
from replay.eval.route_q import CollectSettings, collect_experience

Report = Callable[[str], None]


def add_route_q_arguments(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The collection's and the training's options (`prefix` "route-q-" inside `lvd train all`)."""
    d, q = CollectSettings(), RouteQSettings()
    p.add_argument(f"--{prefix}seed", type=int, default=d.seed, help=f"first training world (default {d.seed})")
    p.add_argument(f"--{prefix}epsilon", type=float, default=d.epsilon, help="chance a 2 s segment explores")
    p.add_argument(
        f"--{prefix}epsilon-near",
        type=float,
        default=d.epsilon_near,
        help=f"... where the free-distance head sees something in the way (default {d.epsilon_near:g})",
    )
    p.add_argument(f"--{prefix}iterations", type=int, default=q.iterations, help="target-network syncs")
    p.add_argument(f"--{prefix}steps", type=int, default=q.steps, help="gradient steps per iteration")
    p.add_argument(
        f"--{prefix}anchor-weight",
        type=float,
        default=q.anchor_weight,
        help=f"weight of the anchor to the imitation ranking (default {q.anchor_weight:g})",
    )


def settings_from(args: argparse.Namespace, episodes: int, prefix: str = "") -> tuple[CollectSettings, RouteQSettings]:
    def get(name: str) -> Any:
        return getattr(args, (prefix + name).replace("-", "_"))

    collect = CollectSettings(
        episodes=episodes,
        seed=get("seed"),
        epsilon=get("epsilon"),
        epsilon_near=get("epsilon-near"),
        max_time=getattr(args, "max_time", None),
    )
    q = RouteQSettings(iterations=get("iterations"), steps=get("steps"), anchor_weight=get("anchor-weight"))
    return collect, q


def route_q(
    net: LvdNet,
    driver: Path,
    work: Path,
    routes: Sequence[str],
    collect: CollectSettings,
    q: RouteQSettings,
    candidates: CandidateSettings,
    report: Report | None = None,
) -> RouteQResult:
    """Collect with the weight file `driver` (`net`'s own) into `work`/experience, then train
    `net`'s Q layers in place on it."""
    collect_experience(driver, work / "experience", routes, collect, report=report)
    episodes = load_experience([work / "experience"])
    return train_route_q(net, episodes, candidate_descriptors(candidates), q, report=report)


def route_q_meta(result: RouteQResult, collect: CollectSettings) -> dict[str, Any]:
    """What a weight file says of its Q-learning."""
    last = result.history[-1]  # iteration 0 (imitation's own values) is always there
    return {
        "route_q": {
            "episodes": result.episodes,
            "transitions": result.transitions,
            "outcomes": result.outcomes,
            "collect": asdict(collect),
            "settings": asdict(result.settings),
            "td_loss": last.td_loss,
            "changed": last.changed,
        }
    }


def add_route_q_command(sub: Any) -> None:
    rq = sub.add_parser("route-q", help="closed-loop Q-learning of the route candidates' scores on a weight file")
    rq.add_argument("--weights", required=True, help="the LVD weight file to start from (it drives the collection)")
    add_out(rq, required=True, help="the weight file written (int8 as shipped)", old_output=False)
    rq.add_argument("--work", required=True, help="directory of the experience (resumed where it holds some)")
    rq.add_argument("--episodes", type=int, default=CollectSettings.episodes, help="training worlds driven")
    rq.add_argument("--max-time", type=float, default=None, help="s of simulated time per episode (smoke runs)")
    add_preset(rq, default="passenger-car", old_vehicle=True)
    add_route_q_arguments(rq)


def cmd_route_q(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    weights, out = Path(args.weights), Path(args.out)
    net, meta = load_lvd(weights)
    candidates = candidate_settings(meta.get("route_candidates"))
    if candidates is None:
        raise ValueError(f"{weights} drives the curvature path: the Q-learning needs route-candidate weights")
    collect, q = settings_from(args, args.episodes)
    result = route_q(net, weights, Path(args.work), vehicle_routes(args.preset), collect, q, candidates, say)
    meta = {**meta, **route_q_meta(result, collect), "stage": f"{meta.get('stage', '')}+route-q"}
    sha = save_model(net, out, config=net.config, metadata=meta, int8=True)
    say(f"train route-q: done in {time.perf_counter() - t0:.0f} s; {out} sha256 {sha}")
    return 0


__all__ = [
    "add_route_q_arguments",
    "add_route_q_command",
    "cmd_route_q",
    "route_q",
    "route_q_meta",
    "settings_from",
]
