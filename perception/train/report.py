"""The training report: docs/training/report.md and its PNG plots (matplotlib, Agg backend).

Plots (`perception.train.report_plots`): the loss per step of every stage with the per-epoch
validation loss, and predicted vs true c on the validation episodes on robust axes. The markdown
holds the exact command, the wall times, the validation errors against predicting the mean, the
closed-loop ablation (imitation only vs imitation + Q-learning on evaluation seeds, where
Q-learning ran) and the weight hashes.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.train import report_plots
from perception.train.free_head import FreeHeadResult
from perception.train.imitation import EpochRecord, ImitationResult
from perception.train.pilotnet import PilotNetResult
from perception.train.q_learning import EvalEpisode, QResult
from perception.train.route_q import RouteQResult


@dataclass(frozen=True)
class DaggerRound:
    """One DAgger round of `lvd train all`: its teacher share, the collection's meta
    (`replay.eval.dagger.collect_round`) and the fine-tuning that followed."""

    index: int
    beta: float
    collection: dict[str, object]
    result: ImitationResult | None


@dataclass
class TrainingSummary:
    command: str
    seed: int
    wall_s: dict[str, float] = field(default_factory=dict)  # stage -> s
    dataset: dict[str, object] = field(default_factory=dict)
    imitation: ImitationResult | None = None
    dagger: list[DaggerRound] = field(default_factory=list)
    sight: float | None = None  # m: `--sight`, the candidates' trusted camera range the last stage relabelled for
    sight_tuning: ImitationResult | None = None  # that stage's fine-tuning
    qlearn: QResult | None = None
    route_q: RouteQResult | None = None  # the route candidates' closed-loop Q-learning (`--route-q-episodes`)
    free_tuning: ImitationResult | None = None  # the fine-tuning with the free-distance head (`--free-tune-epochs`)
    free_head: FreeHeadResult | None = None  # the free-distance head's frozen stage (`--free-epochs`)
    # the rounds driven with the head (`--free-dagger-rounds`)
    free_dagger: list[DaggerRound] = field(default_factory=list)
    route_map: ImitationResult | None = None  # the fine-tuning with the route's offset map (`--route-map-epochs`)
    pilotnet: PilotNetResult | None = None
    ablation: list[EvalEpisode] = field(default_factory=list)
    weights: dict[str, str] = field(default_factory=dict)  # file -> sha256
    notes: list[str] = field(default_factory=list)


def tuning_section(result: ImitationResult | None, title: str, text: str) -> list[str]:
    """A fine-tuning stage's section: its title, what it did, its last two epochs' figures and the
    free-distance MAEs; nothing where the stage did not run."""
    if result is None or not result.history:
        return []
    return [title, "", text, "", *epoch_table(result.history[-2:]), "", *free_mae_table(result.history[-2:]), ""]


def write_plots(summary: TrainingSummary, out_dir: Path) -> list[str]:
    """PNG files written into out_dir (names relative to it; `perception.train.report_plots`)."""
    return report_plots.write_plots(summary.imitation, summary.qlearn, summary.pilotnet, out_dir)


def ablation_table(episodes: Sequence[EvalEpisode]) -> list[str]:
    lines = [
        "| policy | episodes | crash % (collision + off-road) | goal % | stopped % | timeout % | mean progress | "
        "mean deviation from expert (widths) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for policy in sorted({e.policy for e in episodes}):
        eps = [e for e in episodes if e.policy == policy]
        n = len(eps)
        count = Counter(e.outcome for e in eps)
        crash = count["COLLISION"] + count["OFF_ROAD"]
        lines.append(
            f"| {policy} | {n} | {100 * crash / n:.0f} | {100 * count['GOAL'] / n:.0f} | "
            f"{100 * count['STOPPED'] / n:.0f} | {100 * count['TIMEOUT'] / n:.0f} | "
            f"{np.mean([e.progress for e in eps]):.2f} | {np.mean([e.mean_deviation for e in eps]):.2f} |"
        )
    lines += ["", "| route | seed | policy | outcome | progress | sim s |", "|---|---|---|---|---|---|"]
    for e in episodes:
        lines.append(f"| {e.route} | {e.seed} | {e.policy} | {e.outcome} | {e.progress:.2f} | {e.sim_s:.1f} |")
    return lines


STANDARD_NOTES = [
    "Labels: c is `vehicle.sim.expert.path_labels`' curvature of the teacher's driven path over the next 3 s; "
    "w is the traversable width (`candidate_scores.traversable_width`: the widest free corridor across the "
    "road over the next 3 s at the current speed, within the camera's sight, over the road's width; 0 where no"
    " corridor admits the car); the scores are the teacher's of every route-relative candidate from the "
    "simulator's truth (`candidate_scores`), learnt as a softmax at `SCORE_TEMPERATURE`.",
    "The teacher is the camera-limited expert (`--teacher`): it plans round what its camera has shown it and "
    "never drives faster than lets it stop within what it sees. Each episode has its own world and lighting.",
    "The memory holds tau_i consecutive frames at the dataset's camera rate (metadata `camera_hz`): the live "
    "path must push frames at that rate (decimate a faster camera) for the network to see the same time span.",
    "Imitation trains everything: the CNN, the LSTMs, the projections, the c / w heads and the Q layers (on "
    "the candidates' ranking), with colour jitter of the frames. The (c, w)-candidate Q-learning runs only "
    "with `--q-steps` > 0: it would retrain the Q layers the route candidates' scores share.",
    "`--steer-noise`: DART-style recovery data: random steering pulses push the expert off its line and the "
    "frames of the way back teach recovery. PilotNet's label there is the expert's noise-free steering command"
    " (DART), elsewhere the actuated front-wheel angle.",
    "Timings are wall-clock on the shared 2-core machine; torch uses 1 thread, which measured faster than 2 "
    "under that load.",
]


def epoch_table(history: Sequence[EpochRecord]) -> list[str]:
    """The per-epoch validation table of an imitation (or a DAgger round's fine-tuning)."""
    lines = [
        "| epoch | train loss | val loss | val MAE c (1/m) | mean-predictor MAE c | val MAE w "
        "| mean-predictor MAE w | candidate regret (peer) | hits (peer) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in history:
        lines.append(
            f"| {r.epoch} | {r.train_loss:.4f} | {r.val_loss:.4f} | {r.val_mae_c:.5f} | {r.mean_mae_c:.5f} | "
            f"{r.val_mae_w:.4f} | {r.mean_mae_w:.4f} | {r.val_regret:.3f} ({r.prior_regret:.3f}) | "
            f"{r.val_hit_share:.3f} ({r.prior_hit_share:.3f}) |"
        )
    return lines


DAGGER_TITLE = "## DAgger (the learner drives, mixed with the teacher; the teacher labels; fine-tuned on all so far)"
FREE_DAGGER_TITLE = (
    "## DAgger with the free-distance head (`--free-dagger-rounds`: the learner drives with its speed cap and "
    "avoidance; fine-tuned with the head on all so far)"
)


def dagger_section(rounds: Sequence[DaggerRound], title: str = DAGGER_TITLE) -> list[str]:
    """The DAgger rounds: what each drove and what its fine-tuning reached (validated on the dataset's
    and the rounds' episodes together, so its rows do not compare one for one with imitation's)."""
    if not rounds:
        return []
    lines = [title, ""]
    for rnd in rounds:
        c = rnd.collection
        share = c.get("teacher_share")
        measured = "" if not isinstance(share, float) else f" (measured {share:.0%})"
        lines += [
            f"Round {rnd.index}: the teacher's share beta {rnd.beta:.2f}{measured}, {c.get('episodes')} episodes, "
            f"{c.get('samples')} frames, outcomes {c.get('outcomes')}.",
            "",
        ]
        if rnd.result is not None and rnd.result.history:
            shown = rnd.result.history[-2:]
            lines += [*epoch_table(shown), ""]
            if any(math.isfinite(r.val_mae_free) for r in shown):  # fine-tuned with the head
                lines += [*free_mae_table(shown), ""]
    return lines


def free_mae_table(records: Sequence[EpochRecord]) -> list[str]:
    """The free-distance head's validation MAE per epoch against the mean predictor's."""
    return [
        "| epoch | val MAE free (m) | mean-predictor MAE free |",
        "|---|---|---|",
        *[f"| {r.epoch} | {r.val_mae_free:.2f} | {r.mean_mae_free:.2f} |" for r in records],
    ]


def free_head_section(result: FreeHeadResult | None) -> list[str]:
    """The free-distance head's stage: its data, and its validation MAE against the mean predictor's."""
    if result is None or not result.history:
        return []
    lines = [
        "## Free-distance head (`--free-epochs`; the rest of the network frozen)",
        "",
        f"{result.samples} samples ({100 * result.near_share:.0f} % of the training labels with an obstacle "
        f"within sight); latents and labels cached in {result.cache_s:.0f} s, the head trained in "
        f"{result.wall_s - result.cache_s:.0f} s. Validation MAE per candidate offset (m), over all samples and "
        "over those with an obstacle within sight, against the mean predictor's:",
        "",
        "| epoch | train loss | val MAE | mean-predictor MAE | val MAE, obstacle in sight | mean-predictor MAE there |",
        "|---|---|---|---|---|---|",
    ]
    shown = [r for r in result.history if r.epoch % 10 == 0 or r.epoch == len(result.history)]
    lines += [
        f"| {r.epoch} | {r.train_loss:.4f} | {r.val_mae:.2f} | {r.mean_mae:.2f} | {r.val_mae_near:.2f} | "
        f"{r.mean_mae_near:.2f} |"
        for r in shown
    ]
    return [*lines, ""]


def route_q_section(result: RouteQResult | None) -> list[str]:
    """The route candidates' Q-learning: its experience and, per target sync, the losses."""
    if result is None:
        return []
    s = result.settings
    outcomes = ", ".join(f"{n} {o}" for o, n in sorted(result.outcomes.items()))
    return [
        "## Q-learning of the route candidates (closed loop, `--route-q-episodes`)",
        "",
        f"The network drove {result.episodes} training worlds exploring ({outcomes}): {result.transitions} "
        f"transitions. Its Q layers trained on them ({s.n_step}-step returns, gamma {s.gamma:g}, "
        f"{s.iterations} x {s.steps} steps, anchor weight {s.anchor_weight:g}), the rest frozen; TD loss in score "
        "units, the best candidate changed: the share of the recorded states where it is no longer "
        "imitation's.",
        "",
        "| iteration | TD loss | held-out TD loss | anchor (score units²) | best candidate changed | wall s |",
        "|---|---|---|---|---|---|",
        *[
            f"| {r.iteration} | {r.td_loss:.4f} | {r.val_td_loss:.4f} | {r.anchor:.4f} | {r.changed:.1%} | "
            f"{r.wall_s:.0f} |"
            for r in result.history
        ],
        "",
    ]


def write_report(summary: TrainingSummary, path: Path) -> Path:
    """Write the markdown report (and the plots beside it)."""
    plots = write_plots(summary, path.parent)
    total = sum(summary.wall_s.values())
    lines = [
        "# LVD network training report",
        "",
        "Produced by `lvd train all` (replay/train_cli.py); regenerate with the command below.",
        "",
        "```",
        summary.command,
        "```",
        "",
        f"Seed {summary.seed}. Wall time {total:.0f} s in all ({total / 60:.1f} min):",
        "",
        "| stage | wall s |",
        "|---|---|",
        *[f"| {k} | {v:.0f} |" for k, v in summary.wall_s.items()],
        "",
        "## Dataset",
        "",
        f"{summary.dataset.get('episodes')} expert episodes, {summary.dataset.get('samples')} camera frames "
        f"(routes: {', '.join(str(r) for r in summary.dataset.get('routes', []))}), "  # type: ignore[attr-defined]
        f"training seeds from {summary.dataset.get('seed')}, camera "
        f"{summary.dataset.get('settings', {}).get('camera_hz')} Hz.",  # type: ignore[attr-defined]
        "",
    ]
    im = summary.imitation
    if im is not None and im.history:
        lines += [
            "## Imitation (c, w on the teacher's labels; the candidates' ranking on its scores)",
            "",
            f"Split by episode: {len(im.train_episodes)} training, {len(im.val_episodes)} validation episodes.",
            "",
            "Candidate regret: the teacher's best score less the score of the candidate the network ranks "
            "first (score units; a hit costs >= 1); hits: the share of validation frames where that costs a "
            "hit's worth. The peer: always the candidate the teacher ranks first most often.",
            "",
            *epoch_table(im.history),
            "",
        ]
    lines += dagger_section(summary.dagger)
    if summary.sight is not None:
        lines += [
            f"## Relabelled for a sight of {summary.sight:g} m",
            "",
            f"The dataset and every DAgger round relabelled (`lvd train relabel --sight {summary.sight:g}`: the "
            "candidate scores, level 1 and w from the obstacles and the road within that distance), then "
            "fine-tuned on them; the shipped weights' candidates carry that sight.",
            "",
        ]
        tuned = summary.sight_tuning
        if tuned is not None and tuned.history:
            lines += [*epoch_table(tuned.history[-2:]), ""]
    lines += tuning_section(
        summary.free_tuning,
        "## Fine-tuned with the free-distance head (`--free-tune-epochs`)",
        "The network of the stage before with a free-distance head (per candidate offset, how far the car "
        "can go on it before an obstacle or the road's edge, within the candidates' sight; "
        "`candidate_scores.free_distances`), every part trained on all the labels; LVD-NMPC caps its speed "
        "and steers clear with it. Validation free MAE (m) against the mean predictor's:",
    )
    lines += dagger_section(summary.free_dagger, FREE_DAGGER_TITLE)
    lines += tuning_section(
        summary.route_map,
        "## Fine-tuned with the route's offset map (`--route-map-epochs`)",
        "The network of the stage before given a fourth input channel, the route's offset map "
        "(`perception.route_map`: each lateral offset of the route drawn on the ground the camera sees), "
        "its first-layer weights zero at the start, then fine-tuned on every dataset so far:",
    )
    lines += free_head_section(summary.free_head)
    lines += route_q_section(summary.route_q)
    q = summary.qlearn
    if q is not None:
        count = Counter(q.episode_outcomes)
        lines += [
            "## Deep Q-learning (closed loop, Q head over the candidate set)",
            "",
            f"{q.env_steps} closed-loop steps, {len(q.episode_outcomes)} episodes "
            f"({', '.join(f'{n} {o}' for o, n in sorted(count.items()))}), {q.updates} updates, "
            f"{q.target_syncs} target syncs, replay buffer {q.buffer_size} transitions.",
            "",
        ]
        if q.losses:
            lines += [
                f"TD loss: first 100 updates {np.mean(q.losses[:100]):.4f}, last 100 {np.mean(q.losses[-100:]):.4f}.",
                "",
            ]
    pn = summary.pilotnet
    if pn is not None and pn.val_mae:
        lines += [
            "## PilotNet",
            "",
            f"Validation MAE of the steering angle per epoch (rad): {', '.join(f'{v:.4f}' for v in pn.val_mae)}; "
            f"predicting the mean: {pn.mean_mae:.4f}.",
            "",
        ]
        if pn.best_epoch:
            lines += [f"Shipped: the network of epoch {pn.best_epoch}, the lowest validation loss.", ""]
        if pn.val_speed_mae:
            lines += [
                "Validation MAE of the speed (fraction of the top speed; label: the expert's speed command) "
                f"per epoch: {', '.join(f'{v:.4f}' for v in pn.val_speed_mae)}; "
                f"predicting the mean: {pn.mean_speed_mae:.4f}.",
                "",
            ]
    if summary.ablation:
        lines += [
            "## Ablation: imitation only vs imitation + Q-learning (closed loop, evaluation seeds, MPC tracker)",
            "",
            *ablation_table(summary.ablation),
            "",
        ]
    if summary.weights:
        lines += ["## Shipped weights", "", "| file | sha256 |", "|---|---|"]
        lines += [f"| {k} | `{v}` |" for k, v in summary.weights.items()]
        lines.append("")
    if summary.notes:
        lines += ["## Notes", "", *[f"- {n}" for n in summary.notes], ""]
    lines += ["## Plots", "", *[f"![{p}]({p})" for p in plots], ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path
