"""Benchmark: the sequentially linearized MPC (OSQP) against CasADi + IPOPT on the same instances.

Closed loops on the kinematic model (vehicle.model.step), driven by the RTI MPC, on a few
references for both presets. Each tick is an instance; every solver then runs over the instances in
its own pass (so none pollutes another's caches), on the same nonlinear problem (same state,
reference, weights and last applied command):
  rti        - control.mpc.Mpc in RTI mode (one QP about the shifted previous solution): the controller,
               timed in the closed loop (reference building and the model step between ticks)
  rti replay - a fresh RTI controller over the same instances back to back (warm caches)
  converged  - control.mpc.Mpc in converged mode (damped SQP until the input step < tol), warm
  ipopt cold - control.nlp_reference.IpoptReference from a zero initial point
  ipopt warm - the same from its previous solution shifted by one step, with its multipliers
Times are the solve calls alone for IPOPT and the whole tick (linearize, fill, solve) for the MPC.
The cost ratio is J(MPC inputs) / J(IPOPT inputs), both costed on the nonlinear model.
Targets: RTI p99 <= 0.5 ms at N = 30; converged >= 20x faster than warm IPOPT at cost ratio <= 1.001.

Usage: .venv/bin/python bench/mpc.py [--ticks 80] [--tol 1e-4]
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from control import reference as ref
from control.mpc import Mpc, MpcSettings
from control.nlp_reference import IpoptReference, NlpSolution, casadi_available
from vehicle.model import step
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams


def _scenarios() -> list[tuple[str, VehicleParams, float, ref.Path]]:
    return [
        ("model-car arc r=3", MODEL_CAR, 1.5, ref.arc(3.0, 5.0)),
        ("model-car sinusoid", MODEL_CAR, 2.0, ref.sinusoid(40.0, 0.5, 6.0)),
        ("passenger arc r=80", PASSENGER_CAR, 15.0, ref.arc(80.0, 3.0)),
        ("passenger s-bend r=40", PASSENGER_CAR, 10.0, ref.s_bend(40.0, 1.2)),
    ]


def _shift(states: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = np.concatenate((states[1:], states[-1:]), axis=0)
    u = np.concatenate((inputs[1:], inputs[-1:]), axis=0)
    return z, u


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=80, help="closed-loop ticks per scenario")
    ap.add_argument("--tol", type=float, default=1e-4, help="converged mode: input step tolerance")
    ap.add_argument("--warmup", type=int, default=3, help="ticks per scenario left out of the statistics")
    args = ap.parse_args(argv)
    missing = casadi_available()
    if missing is not None:
        print(f"skipped: {missing}")
        return 0

    n_h, dt = 30, 0.1
    times: dict[str, list[float]] = {"rti": [], "rti replay": [], "converged": [], "ipopt cold": [], "ipopt warm": []}
    ratios: dict[str, list[float]] = {"rti": [], "rti replay": [], "converged": [], "ipopt cold": []}
    sqp_iters: list[int] = []
    fallbacks = 0
    for _name, params, v, path in _scenarios():
        # pass 1: the RTI controller drives the closed loop; its ticks are the instances
        rti = Mpc(params, MpcSettings(horizon_steps=n_h, dt=dt))
        u_applied = np.array([v, 0.0])
        rti.reset(u_applied)
        z = path.sample(0.0)
        s_hint = 0.0
        instances = []
        for _ in range(args.ticks):
            zd = path.desired_trajectory(z, v, n_h, dt, hint=s_hint, window=5 * v, cg_to_rear=params.cg_to_rear)
            s_hint = float(path.project(z[:2], s_hint, 5 * v))
            r = rti.step(z, zd, w=0.5, u_prev=u_applied)
            fallbacks += int(r.fallback)
            instances.append((z.copy(), zd, u_applied.copy(), r))
            u_applied = np.array([r.speed, r.slip])
            z = step(z, u_applied, dt, params.cg_to_rear)
        # pass 1b: a fresh RTI controller replays the instances back to back (warm caches)
        replay = Mpc(params, MpcSettings(horizon_steps=n_h, dt=dt))
        replay.reset(instances[0][2])
        replays = [replay.step(z, zd, w=0.5, u_prev=u_prev) for z, zd, u_prev, _ in instances]
        # pass 2: converged mode on the same instances (same state, reference and last command)
        conv = Mpc(params, MpcSettings(horizon_steps=n_h, dt=dt, mode="converged", sqp_step_tol=args.tol))
        conv.reset(instances[0][2])
        problems = []
        conv_results = []
        for z, zd, u_prev, _ in instances:
            c = conv.step(z, zd, w=0.5, u_prev=u_prev)
            fallbacks += int(c.fallback)
            pd = conv.last_problem
            assert pd is not None
            problems.append(pd)
            conv_results.append(c)
        # passes 3 and 4: IPOPT cold, then warm (shifted previous solution and multipliers)
        nlp = IpoptReference(n_h, dt, params.cg_to_rear)
        colds = [nlp.solve(pd, guess=None, warm=False) for pd in problems]
        nlp = IpoptReference(n_h, dt, params.cg_to_rear)
        warms: list[NlpSolution] = []
        guess = (conv_results[0].states, conv_results[0].inputs)
        for pd in problems:
            w_sol = nlp.solve(pd, guess=guess, warm=bool(warms))
            warms.append(w_sol)
            guess = _shift(w_sol.states, w_sol.inputs)
        for k, ((_, _, _, r), rp, c, pd, cold, warm) in enumerate(
            zip(instances, replays, conv_results, problems, colds, warms, strict=True)
        ):
            if k < args.warmup or r.fallback or rp.fallback or c.fallback or not warm.success:
                continue
            times["rti"].append(r.stats.solve_time_s)
            times["rti replay"].append(rp.stats.solve_time_s)
            ratios["rti replay"].append(pd.cost(rp.inputs) / pd.cost(warm.inputs))
            times["converged"].append(c.stats.solve_time_s)
            times["ipopt cold"].append(cold.solve_time_s)
            times["ipopt warm"].append(warm.solve_time_s)
            j_ref = pd.cost(warm.inputs)
            ratios["converged"].append(pd.cost(c.inputs) / j_ref)
            ratios["rti"].append(pd.cost(r.inputs) / j_ref)
            ratios["ipopt cold"].append(pd.cost(cold.inputs) / j_ref)
            sqp_iters.append(c.stats.sqp_iterations)

    print(
        f"MPC N={n_h} dt={dt} s; {len(times['rti'])} instances over {len(_scenarios())} closed loops; "
        f"fallbacks {fallbacks}; converged mode: median {np.median(sqp_iters):.0f} QPs (tol {args.tol:g})"
    )
    print(
        f"{'solver':<12} {'median ms':>10} {'p99 ms':>10} {'max ms':>10} {'cost ratio max':>15} {'cost ratio med':>15}"
    )
    for key, ts in times.items():
        t = np.array(ts) * 1e3
        rs = ratios.get(key)
        r_max = f"{max(rs):.6f}" if rs else "1 (reference)"
        r_med = f"{np.median(rs):.6f}" if rs else "1 (reference)"
        print(f"{key:<12} {np.median(t):>10.3f} {np.percentile(t, 99):>10.3f} {t.max():>10.3f} {r_max:>15} {r_med:>15}")
    rti_p99 = float(np.percentile(np.array(times["rti"]) * 1e3, 99))
    speedup = float(np.median(times["ipopt warm"]) / np.median(times["converged"]))
    cost_ratio = max(ratios["converged"])
    print(f"rti_p99_ms={rti_p99:.3f} speedup_vs_ipopt_warm={speedup:.1f} cost_ratio={cost_ratio:.6f}")
    return 0 if math.isfinite(cost_ratio) else 1


if __name__ == "__main__":
    sys.exit(main())
