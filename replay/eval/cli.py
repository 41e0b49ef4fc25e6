"""`lvd eval`: closed-loop trials (the paper's Table I, experiment I, in our simulator) and
`lvd eval offline LOGS...` (experiment III's protocol on recorded drives).

    lvd eval --policies lvd-nmpc,dwa-nmpc,pilotnet --routes all --trials 20 --seed 1000000 \\
             --out DIR [--fast] [--workers N]
    lvd eval --validation ...   (the validation worlds, seeds from 900000: to choose variants on)
    lvd eval offline LOGS... [--policies ...] [--out DIR]
    lvd eval audit [--routes all] [--trials 20] [--seed 1000000] [--out DIR]

`bridge/cli/main.py` wires `add_eval_commands(subparsers)` / `run_eval_command(args)`; `python -m
replay.eval.cli ...` runs it stand-alone.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from bridge.cli.conventions import add_preset, add_verbosity, apply_verbosity
from control.policies.factory import DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS, PolicyError
from control.policies.interface import POLICY_NAMES
from replay.eval.methods import default_methods, is_world_method, method_names
from vehicle.progress import say as say_line
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START, SeedSet, seed_split

DEFAULT_POLICIES = ",".join(POLICY_NAMES)  # the daemon's; `methods.method_names()` lists every one


def _policies(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in method_names()]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown policy {', '.join(bad) or '(none)'}: choose from {', '.join(method_names())}"
        )
    return names


def _weights(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--lvd-weights", type=Path, default=DEFAULT_LVD_WEIGHTS, help="LVD-NMPC weights (.pt)")
    parser.add_argument("--pilotnet-weights", type=Path, default=DEFAULT_PILOTNET_WEIGHTS, help="PilotNet weights")


def add_eval_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """The `eval` command (and its `offline` sub-command) on a CLI's sub-parsers."""
    ev = subparsers.add_parser(
        "eval",
        help="closed-loop goal-navigation trials: the paper's Table I in our simulator",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ev.add_argument("--policies", type=_policies, default=None,
                    help="comma-separated (default: every method with --fast, else the daemon's policies)")  # fmt: skip
    ev.add_argument("--no-audit", action="store_true", help="no scenario audit in the report")
    ev.add_argument("--choice-audit", action="store_true",
                    help="judge LVD-NMPC's candidate at every frame on the simulator's truth: why it crashed "
                    "(--fast; a report section)")  # fmt: skip
    ev.add_argument("--no-detector-check", dest="lvd_detector_check", action="store_false", default=None,
                    help="LVD-NMPC's network alone, without its detector check (models.lvd_detector_check: "
                    "on by default)")  # fmt: skip
    ev.add_argument("--fresh", action="store_true",
                    help="run every trial again (default: reuse the finished trials kept in OUT/trials)")  # fmt: skip
    ev.add_argument("--routes", default="all", help="comma-separated route names, or all (the 10-route set)")
    ev.add_argument("--trials", type=int, default=20, help="trials (worlds) per route (20 x 10 routes: 200)")
    ev.add_argument("--seed", type=int, default=None,
                    help=f"first seed; trial i: +i (default {EVAL_SEED_START}: the Table I worlds)")  # fmt: skip
    ev.add_argument("--validation", action="store_true",
                    help=f"the validation worlds (seeds {VALIDATION_SEED_START} .. {EVAL_SEED_START - 1}, in no "
                    "training set) instead: for choosing among variants and checkpoints")  # fmt: skip
    ev.add_argument("-o", "--out", type=Path, default=Path("eval"), help="report folder")
    ev.add_argument("--fast", action="store_true", help="simulated time, no transport (default: real time)")
    ev.add_argument("--workers", type=int, default=None,
                    help="worker processes (default: with --fast one per CPU core; else 1: real time)")  # fmt: skip
    ev.add_argument("--cluster", default=None, metavar="ADDRESS",
                    help="run the trials on this Dask scheduler (tcp://HOST:PORT; the `cluster` extra)")  # fmt: skip
    ev.add_argument("--max-time", type=float, default=None, help="s of simulated time per trial (default: route's)")
    ev.add_argument("--detector-worlds", type=int, default=2, help="worlds per route for the detector figures")
    ev.add_argument("--detector-frames", type=int, default=20, help="frames per world (0: skip)")
    ev.add_argument("--no-plots", action="store_true", help="no PNG figures")
    ev.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="daemon configuration override (transport mode), as `lvd run --set`")  # fmt: skip
    _weights(ev)
    sub = ev.add_subparsers(dest="eval_command")
    off = sub.add_parser(
        "offline",
        help="the paper's experiment III: each method's desired trajectory on logged frames vs the driven path",
    )
    off.add_argument("logs", nargs="+", type=Path, help="log files or run directories (lvd sim record, nuScenes)")
    off.add_argument("--policies", dest="offline_policies", type=_policies, default=None, help="comma-separated")
    off.add_argument(
        "-o", "--out", dest="offline_out", type=Path, default=None, help="write offline.md / offline.json here"
    )
    off.add_argument("--max-frames", type=int, default=None, help="frames per log (default: all)")
    _weights(off)
    aud = sub.add_parser(
        "audit",
        help="the scenario audit: obstacles per evaluation world, solved by the privileged and camera-limited experts",
    )
    aud.add_argument("--routes", dest="audit_routes", default="all", help="comma-separated route names, or all")
    aud.add_argument("--trials", dest="audit_trials", type=int, default=20, help="worlds per route")
    aud.add_argument("--seed", dest="audit_seed", type=int, default=EVAL_SEED_START, help="first evaluation seed")
    aud.add_argument("-o", "--out", dest="audit_out", type=Path, default=None, help="write audit.md / audit.json here")
    dag = sub.add_parser(
        "dagger",
        help="a DAgger round: LVD-NMPC drives training worlds mixed with the camera-limited expert; shards labelled",
    )
    dag.add_argument("-o", "--out", dest="dagger_out", type=Path, required=True, help="the round's shard directory")
    dag.add_argument("--round", dest="dagger_round", type=int, default=1, help="1-based: sets the teacher's share")
    dag.add_argument("--episodes", dest="dagger_episodes", type=int, default=48)
    dag.add_argument("--beta0", type=float, default=0.5, help="the teacher's share of the driving in round 1")
    dag.add_argument("--seed", dest="dagger_seed", type=int, default=500_000, help="first training world of round 1")
    add_preset(dag, default="passenger-car", old_vehicle=True, help="the vehicle preset whose routes are driven")
    dag.add_argument("--lvd-weights", dest="dagger_weights", type=Path, default=DEFAULT_LVD_WEIGHTS)
    return ev


def run_eval_command(args: argparse.Namespace) -> int:
    if getattr(args, "eval_command", None) == "offline":
        return _offline(args)
    if getattr(args, "eval_command", None) == "audit":
        return _audit(args)
    if getattr(args, "eval_command", None) == "dagger":
        return _dagger(args)
    return _closed_loop(args)


def _first_seed(seed: int | None, validation: bool) -> int:
    """The run's first seed: `seed`, else the first of its set; with `validation` it must be a validation seed."""
    from replay.eval.trial_setup import EvaluationError

    if seed is None:
        return VALIDATION_SEED_START if validation else EVAL_SEED_START
    if validation and (seed < 0 or seed_split(seed) is not SeedSet.VALIDATION):
        raise EvaluationError(
            f"--validation with seed {seed}: validation seeds are {VALIDATION_SEED_START:,} .. {EVAL_SEED_START - 1:,}"
        )
    return seed


def _closed_loop(args: argparse.Namespace) -> int:
    from replay.eval.audit import audit
    from replay.eval.checkpoints import TrialStore
    from replay.eval.closed_loop import plan_jobs, run_evaluation
    from replay.eval.report import Figures, RunInfo, detector_performance, model_car_figures, write_report
    from replay.eval.trial_setup import EvaluationError, resolve_routes, trial_seeds
    from vehicle.sim.routes import params_for

    command = "lvd " + " ".join(shlex.quote(a) for a in getattr(args, "argv", None) or sys.argv[1:])
    wall0 = time.perf_counter()
    if args.policies is None:
        args.policies = list(default_methods(args.fast))
    try:
        args.seed = _first_seed(args.seed, args.validation)
        routes = resolve_routes(args.routes)
        if args.workers is None:
            args.workers = len(os.sched_getaffinity(0)) if args.fast else 1
        if args.workers < 1:
            raise EvaluationError("--workers must be at least 1")
        jobs = plan_jobs(
            args.policies,
            routes,
            args.trials,
            args.seed,
            fast=args.fast,
            max_time=args.max_time,
            lvd_weights=args.lvd_weights,
            pilotnet_weights=args.pilotnet_weights,
            overrides=tuple(args.overrides),
            choice_audit=args.choice_audit,
            lvd_detector=args.lvd_detector_check,
        )
        if args.choice_audit and not args.fast:
            raise EvaluationError("--choice-audit needs --fast (it judges each frame on the simulated world)")
        for name in args.policies:  # fail before the first trial if a policy cannot be built
            if not is_world_method(name):  # (a world method is built per trial's world)
                _maker(args, name, params_for(routes[0]))
    except (EvaluationError, PolicyError) as exc:
        print(f"lvd eval: {exc}", file=sys.stderr)
        return 2
    say = _say
    say(f"lvd eval: {len(jobs)} trials ({', '.join(args.policies)} x {len(routes)} routes x {args.trials}), "
        f"{'fast' if args.fast else 'transport (real time)'}, {args.workers} worker(s) -> {args.out}")  # fmt: skip
    try:
        store = None if args.fresh else TrialStore(args.out / "trials")
        records = run_evaluation(jobs, workers=args.workers, cluster=args.cluster, store=store)
    except EvaluationError as exc:
        print(f"lvd eval: {exc}", file=sys.stderr)
        return 2
    figures = Figures()
    if not args.no_plots:
        say("lvd eval: the 10 m model-car drive and the candidate paths")
        shipped = [n for n in args.policies if not is_world_method(n)]
        figs, _ = model_car_figures(args.out, shipped, lambda name, p: _maker(args, name, p))
        figures = figs
    detector = None
    if args.detector_frames > 0 and "dwa-nmpc" in args.policies:
        say("lvd eval: measuring the obstacle detector")
        detector = detector_performance(routes, args.detector_worlds, args.detector_frames)
    scenario = None
    if not args.no_audit:
        say("lvd eval: the scenario audit (the experts' outcomes from the trials, else a drive of each)")
        scenario = audit(routes, trial_seeds(args.seed, args.trials), records)
    run = RunInfo(
        command=command,
        wall_s=time.perf_counter() - wall0,
        seed=args.seed,
        trials=args.trials,
        fast=args.fast,
        policies=list(args.policies),
        routes=routes,
        workers=args.workers,
        detector_check=_detector_check(args.lvd_detector_check),
    )
    md, js = write_report(
        args.out, records, run, detector=detector, figures=figures, plots=not args.no_plots, audit=scenario
    )
    say(f"lvd eval: {md} and {js} written ({run.wall_s:.1f} s)")
    return 0


def _detector_check(flag: bool | None) -> bool:
    """Whether LVD-NMPC ran with its detector check: the flag, else the daemon's default."""
    from bridge.daemon.config import DaemonSettings

    return DaemonSettings().models.lvd_detector_check if flag is None else flag


def _maker(args: argparse.Namespace, name: str, params: object) -> object:
    from replay.eval.trial_setup import make_policy
    from vehicle.params import VehicleParams

    assert isinstance(params, VehicleParams)
    return make_policy(
        name,
        params,
        lvd_weights=args.lvd_weights,
        pilotnet_weights=args.pilotnet_weights,
        lvd_detector=getattr(args, "lvd_detector_check", None),
    )


def _offline(args: argparse.Namespace) -> int:
    from replay.eval.offline import OfflineError, evaluate_logs, format_table, write_offline

    policies = args.offline_policies or _policies(DEFAULT_POLICIES)
    try:
        result = evaluate_logs(
            args.logs,
            policies,
            lvd_weights=args.lvd_weights,
            pilotnet_weights=args.pilotnet_weights,
            max_frames=args.max_frames,
            report=_say,
        )
    except (OfflineError, PolicyError, OSError) as exc:
        print(f"lvd eval offline: {exc}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.offline_out is not None:
        md, js = write_offline(args.offline_out, result)
        _say(f"lvd eval offline: {md} and {js} written")
    return 0


def _audit(args: argparse.Namespace) -> int:
    import json

    from replay.eval.audit import audit, format_audit
    from replay.eval.trial_setup import EvaluationError, resolve_routes, trial_seeds

    try:
        routes = resolve_routes(args.audit_routes)
        seeds = trial_seeds(args.audit_seed, args.audit_trials)
    except EvaluationError as exc:
        print(f"lvd eval audit: {exc}", file=sys.stderr)
        return 2
    _say(f"lvd eval audit: {len(routes)} routes x {len(seeds)} worlds, both experts driving each")
    result = audit(routes, seeds)
    text = format_audit(result)
    print(text, end="")
    if args.audit_out is not None:
        args.audit_out.mkdir(parents=True, exist_ok=True)
        (args.audit_out / "audit.md").write_text("# Scenario audit\n\n" + text)
        (args.audit_out / "audit.json").write_text(json.dumps(result.to_json(), indent=2) + "\n")
        _say(f"lvd eval audit: {args.audit_out / 'audit.md'} and audit.json written")
    return 0 if result.expert_solves_all and result.camera_expert_within_bound else 1


def _dagger(args: argparse.Namespace) -> int:
    from perception.train.dataset import DatasetSettings, vehicle_routes
    from perception.weights import WeightsError, load_lvd
    from replay.eval.dagger import DaggerSettings, collect_round

    if args.dagger_round < 1 or args.dagger_episodes < 1 or not 0.0 <= args.beta0 <= 1.0:
        print("lvd eval dagger: --round and --episodes must be >= 1 and --beta0 in [0, 1]", file=sys.stderr)
        return 2
    try:
        net, _ = load_lvd(args.dagger_weights)
        routes = vehicle_routes(args.preset)
        if not routes:
            raise ValueError(f"no routes for vehicle {args.preset!r}")
        settings = DaggerSettings(episodes=args.dagger_episodes, beta0=args.beta0, seed=args.dagger_seed)
        out, rnd = args.dagger_out, args.dagger_round
        collect_round(args.dagger_weights, out, rnd, routes, settings, DatasetSettings(), net.config)
    except (WeightsError, OSError, ValueError) as exc:
        print(f"lvd eval dagger: {exc}", file=sys.stderr)
        return 2
    return 0


def _say(line: str) -> None:
    say_line(line)  # stderr, silent under -q


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lvd")
    sub = parser.add_subparsers(dest="command", required=True)
    add_eval_commands(sub)
    add_verbosity(parser)
    raw = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(raw)
    apply_verbosity(parser, args)
    args.argv = raw
    return run_eval_command(args)


if __name__ == "__main__":
    raise SystemExit(main())
