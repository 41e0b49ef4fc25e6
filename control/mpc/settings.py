"""The MPC's configuration (`control.mpc.solver.Mpc` implements it; its docstring is the spec)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class MpcSettings(BaseModel):
    """Configuration of the MPC (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    horizon_steps: int = Field(default=30, ge=2, le=1000, description="N, prediction steps")
    dt: float = Field(default=0.1, gt=0, description="prediction step, s (N dt ~ 3 s)")
    control_period: float | None = Field(
        default=None, gt=0, description="time between ticks, s, for the first-step rate bound; None: dt"
    )
    mode: Literal["rti", "converged"] = Field(
        default="rti", description="rti: one linearization per tick (real-time iteration); converged: SQP to tolerance"
    )
    sqp_max_iter: int = Field(default=10, ge=1, description="linearizations per tick in converged mode")
    sqp_step_tol: float = Field(default=1e-6, gt=0, description="converged when max |step| in (z, u) is below this")
    sqp_cost_tol: float = Field(
        default=0.0,
        ge=0,
        description="also converged after a full step whose nonlinear J matches the QP's prediction to this "
        "fraction (the linearization is exact to tolerance along it); 0: the step test only",
    )
    weight_floor: float = Field(
        default=0.02, gt=0, le=0.5, description="least share of the tracking (w) and input (1 - w) weights"
    )
    position_scale: float = Field(
        default=0.25, gt=0, description="cost normalisation of the position error (this much costs 1), m"
    )
    heading_scale: float = Field(
        default=0.2, gt=0, description="cost normalisation of the heading error (this much costs 1), rad"
    )
    speed_scale: float = Field(
        default=1.0, gt=0, description="cost normalisation of the speed error (this much costs 1), m/s"
    )
    slip_scale: float = Field(
        default=0.1, gt=0, description="cost normalisation of the slip (sideslip) angle (this much costs 1), rad"
    )
    tracking_bound_min: float = Field(default=0.2, gt=0, description="cross-track bound at w = 0, m")
    tracking_bound_max: float = Field(default=1.0, gt=0, description="cross-track bound at w = 1, m")
    slack_l1: float = Field(default=100.0, ge=0, description="L1 penalty of the cross-track slack, per m")
    slack_l2: float = Field(default=10.0, gt=0, description="L2 penalty of the cross-track slack, per m^2")
    deadline_s: float | None = Field(default=None, ge=0, description="a tick slower than this falls back")
    failure_limit: int = Field(default=5, ge=1, description="consecutive failures before stop_requested")
    # a start this far from where the previous plan put the car is a pose jump (a relocalization; the
    # simulator's restart of a route): the old plan, linearized about another place and heading, is
    # no guess for the new one (from it OSQP took 1000-6000 iterations, 45 ms, five ticks running)
    replan_distance: float = Field(
        default=2.0, gt=0, description="a start this far from the previous plan's drops it as the guess, m"
    )
    replan_heading: float = Field(
        default=0.5, gt=0, description="a start's heading this far from the previous plan's drops it too, rad"
    )
    osqp_max_iter: int = Field(default=10000, ge=1, description="OSQP iterations of a solve at most")
    # 40: on the bench's closed loops 99 % of ticks converge within 40 iterations and the rest are
    # within rti_max_residual of feasible there (p99 0.59 -> 0.42 ms, the same tracking)
    rti_max_iter: int | None = Field(
        default=40,
        ge=1,
        description="RTI: OSQP iterations per tick when the iterate is then within rti_max_residual of "
        "feasible (real-time iteration: the next tick starts from it); a solve further off goes on to "
        "osqp_max_iter. None: every tick solved to tolerance",
    )
    # the speed caps' slip bounds bind over the whole horizon on a curve the car cannot take at the
    # speed (25 m/s, a reference past 6 m/s^2): their duals then carry the horizon's lever (the whole
    # tracking error's gradient) and OSQP's ADMM takes thousands of iterations to build them up.
    # Within this budget the tick keeps the caps; past it the tick is solved with the fixed limits
    # (the plan before the caps) and only the applied input is capped, as the envelope would
    caps_max_iter: int = Field(
        default=500,
        ge=1,
        description="OSQP iterations a tick's QP with the speed caps (vehicle.steer_caps) may take; past "
        "them the tick relaxes the caps to the fixed steering limits, except on the applied input "
        "(MpcStats.caps_relaxed)",
    )
    # 0.003: the predicted plan then meets its bounds to 0.003 (the applied input is projected onto
    # them exactly); 0.001 made the bench's stalled ticks go on (p99 0.67 ms)
    rti_max_residual: float = Field(
        default=0.003, gt=0, description="RTI: the largest primal residual (m, rad, m/s) of an iterate cut short"
    )
    # the QP's variables are steps from the guess: small, so the absolute tolerance governs (scaled units)
    osqp_eps_abs: float = Field(default=1e-4, gt=0, description="OSQP's absolute tolerance (scaled units)")
    osqp_eps_rel: float = Field(default=1e-5, gt=0, description="OSQP's relative tolerance")
    osqp_polishing: bool = Field(default=False, description="OSQP's solution polishing (slower, more exact)")
    osqp_check_termination: int = Field(
        default=5, ge=1, description="OSQP checks convergence every this many iterations"
    )
    osqp_check_dualgap: bool = Field(
        default=False,
        description="OSQP 1.x's duality-gap criterion on top of the residuals: with the L1 slack active (far off "
        "the path) it held solves at thousands of iterations after both residuals were within tolerance",
    )
    qp_scaling: Literal["fixed", "osqp"] = Field(
        default="fixed",
        description="fixed: one Ruiz equilibration at set-up, reused every tick (OSQP's scaling off); "
        "osqp: OSQP re-equilibrates on every update (slower: it redoes it each tick)",
    )
    warm_start_dual: bool = Field(default=True, description="RTI: start OSQP from the shifted previous dual too")
    qp_scaling_iterations: int = Field(
        default=2,
        ge=0,
        le=50,
        description="Ruiz passes of the fixed scaling (2 already equilibrate this QP; 15 gave the same iterations)",
    )
    osqp_rho: float = Field(default=0.1, gt=0, description="OSQP's initial ADMM step")
    # converged mode: every QP starts from the previous tick's solution (shifted) or the previous
    # QP's, and is solved to tolerance. Over-relaxing such a close start overshoots: on bench/mpc.py's
    # instances 1.4 takes 5 iterations at the median against 10 at 1.6 (mean 11.4 against 13.8), at
    # the same cost (ratio to IPOPT 1.00035 max; 1.2 was as fast but 1.00098 max)
    osqp_alpha: float | None = Field(
        default=None,
        gt=0,
        lt=2,
        description="OSQP's ADMM relaxation; None: OSQP's 1.6 in RTI mode, 1.4 in converged mode",
    )
    osqp_adaptive_rho_interval: int = Field(
        default=25, ge=0, description="iterations between rho updates (each refactors); 0: OSQP's time-based rule"
    )
