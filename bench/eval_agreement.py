"""Benchmark: does `lvd eval --fast` tell the same story as the real daemon?

Runs the same trials twice: once in transport mode (the real daemon over loopback Zenoh and the
`virtual` CAN bus against the real-time simulator, `lvd eval` without `--fast`), once in fast mode
(the same policy code in simulated time, no transport). Prints per trial both outcomes and the
distance each drove, and the count of trials whose outcomes agree (issue 18's target: at least
18 of 20). Transport trials run in real time, one at a time: keep the machine quiet.

Usage: .venv/bin/python bench/eval_agreement.py [--policy dwa-nmpc] [--trials 2] [--seed 2000000]
       [--routes all]
"""

from __future__ import annotations

import argparse
import sys
import time

from replay.eval.closed_loop import plan_jobs, run_evaluation
from replay.eval.trial_setup import info, resolve_routes
from vehicle.sim.trial_record import TrialRecord


def _run(policy: str, routes: list[str], trials: int, seed: int, fast: bool) -> tuple[list[TrialRecord], float]:
    jobs = plan_jobs([policy], routes, trials, seed, fast=fast)
    t0 = time.perf_counter()
    records = run_evaluation(jobs, workers=1, report=lambda line: print(line, file=sys.stderr, flush=True))
    return records, time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="dwa-nmpc", help="a daemon policy (lvd-nmpc, dwa-nmpc, pilotnet)")
    parser.add_argument("--trials", type=int, default=2, help="worlds per route")
    parser.add_argument("--seed", type=int, default=2_000_000, help="first evaluation seed")
    parser.add_argument("--routes", default="all")
    args = parser.parse_args()
    routes = resolve_routes(args.routes)
    transport, transport_s = _run(args.policy, routes, args.trials, args.seed, fast=False)
    fast, fast_s = _run(args.policy, routes, args.trials, args.seed, fast=True)
    print(f"{args.policy}: {len(fast)} trials, transport (real time) vs fast (simulated time)")
    print(f"{'route':<16} {'seed':>8} {'transport':<12} {'m':>5} {'fast':<12} {'m':>5} agree")
    agree = 0
    for t, f in zip(transport, fast, strict=True):
        same = t.outcome is f.outcome
        agree += same
        print(
            f"{t.route:<16} {t.seed:>8} {t.outcome.name:<12} {info(t, 'distance'):>5.0f} "
            f"{f.outcome.name:<12} {info(f, 'distance'):>5.0f} {'yes' if same else 'NO'}"
        )
    n = len(fast)
    print(f"agreement {agree}/{n}; wall: transport {transport_s:.0f} s, fast {fast_s:.0f} s")
    pct = 100.0 * agree / n
    print(f"agreement={agree}/{n} agreement_pct={pct:.0f} transport_s={transport_s:.0f} fast_s={fast_s:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
