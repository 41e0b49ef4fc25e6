"""The paper's constrained NMPC as a sequentially linearized MPC solved by OSQP.

Problem (per tick, horizon N steps of dt):

    min  sum_k (z_d,k - z_k)^T Q (z_d,k - z_k) + (u_k - u_d,k)^T R (u_k - u_d,k) + l1 s_k + l2 s_k^2
    s.t. z_0 = current state
         z_k+1 = f(z_k, u_k) + h                  (nominal kinematic model, vision correction h)
         0 <= v_k <= max_speed, |omega_k| <= max_slip
         rate bounds on u_k - u_k-1 (k = 0 against the last applied command)
         |n_k . (p_k - p_d,k)| <= e_max + s_k, s_k >= 0   (soft cross-track bound)

f is linearized about a guess trajectory (zbar, ubar) and the QP is solved by OSQP. Its variables
are the steps from the guess (dz_k+1 = A_k dz_k + B_k du_k - d_k, d_k the guess's defect), so they
are small whatever the speed and position and OSQP's absolute tolerance is the one that matters.
RTI mode (default) solves one QP per tick about the previous solution shifted by one step.
Converged mode re-linearizes (SQP) until the input step is below `sqp_step_tol` (or, with
`sqp_cost_tol`, a full step lands where the QP predicted): each QP gives a direction on the inputs,
the step is halved until the nonlinear cost (states from a rollout, so the iterate stays dynamically
feasible) does not increase; without such globalization the full-step SQP oscillated on
passenger-car instances.

Speed (a tick is a few hundred microseconds, and every numpy call costs ~2 us here whatever its
size): the QP is scaled once at set-up (`QpScaling`, Ruiz as OSQP does it) and OSQP's own scaling is
off, because OSQP re-equilibrates on every matrix update, about half of the tick; the fill uses few,
fused numpy calls on preallocated arrays; OSQP starts from the shifted primal and dual; rho adapts on
a fixed iteration interval (OSQP's default rule is time-based, so not reproducible); OSQP 1.x's
duality-gap termination test is off (see `osqp_check_dualgap`).

The desired states are (x, y, rho) with rho the body heading; on a curve the path tangent is the
course rho + omega, so build z_d with `Path.desired_trajectory(..., cg_to_rear=l_r)` (it subtracts
asin(l_r kappa)); a tangent-as-heading reference biases the steady-state steering by ~l_r / R.

Weighting (the paper: diag(Q) = w, diag(R) = 1 - w, w the traversable width in [0, 1]):

    Q = max(w, floor)     * diag(1 / position_scale^2, 1 / position_scale^2, 1 / heading_scale^2)
    R = max(1 - w, floor) * diag(1 / speed_scale^2, 1 / slip_scale^2)

The scales make the three state terms and the two input terms dimensionless: an error of one
`position_scale` (m) costs as much as one `heading_scale` (rad), a deviation of one `speed_scale`
(m/s) as much as one `slip_scale` (rad). The floor keeps both Q and R positive definite at w = 0 and
w = 1, so the QP stays strictly convex. The paper's u^T R u penalises the raw input, which would pull
the speed to zero; we penalise the deviation from the feed-forward input u_d implied by z_d (speed
from the spacing of the desired points, slip from their heading change), which is the paper's term
when u_d = 0 (pass `u_desired=np.zeros((N, 2))` to get it exactly).

The cross-track bound e_max = tracking_bound_min + w (tracking_bound_max - tracking_bound_min): a
wide road relaxes it (the paper). It is soft (slack with an L1 + L2 penalty, by default 100 per m
and 10 per m^2, against 16 w per m^2 of position error), so the QP is always feasible.
The omega rate bound is max_steer_rate * l_r / L: d(omega)/d(delta) >= l_r / L on the whole
steering range, so it keeps the front-wheel rate within max_steer_rate. The speed rate is bounded
by max_accel and max_decel.

Pure computation: no I/O, no asyncio. `Mpc.step` never raises: bad input, a failed, non-finite or
late solve gives the shifted previous solution (fallback=True), and after `failure_limit`
consecutive failures the result asks for a stop (stop_requested=True).
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import osqp
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from control.mpc_problem import QpScaling, QpStructure, build_structure, ruiz_scaling
from control.reference import align_heading
from vehicle.model import max_slip, slip_to_steer
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]

_INF = 1e30
_OSQP_SOLVED = 1  # osqp.SolverStatus.OSQP_SOLVED
# OSQP_SOLVED_INACCURATE: the residuals met the tolerances relaxed by OSQP's `eps_*_inacc`. In RTI
# the next tick starts from this iterate anyway; treating it as a failure stopped the car when a
# new vision output moved the reference far (the QP's first iterations after a jump).
_OSQP_SOLVED_INACCURATE = 2
# OSQP_SIGINT: OSQP installs its own SIGINT handler for the length of a solve and swallows a Ctrl-C
# (or `kill -INT`) that lands there; the tick is given up and the signal handed back to the process
_OSQP_SIGINT = 10
# OSQP_MAX_ITER_REACHED: accepted in RTI with `rti_max_iter` when the residual is small (see there)
_OSQP_MAX_ITER_REACHED = 7


class MpcSettings(BaseModel):
    """Configuration of the MPC (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    horizon_steps: int = Field(default=30, ge=2, le=1000, description="N, prediction steps")
    dt: float = Field(default=0.1, gt=0, description="prediction step, s (N dt ~ 3 s)")
    control_period: float | None = Field(
        default=None, gt=0, description="time between ticks, s, for the first-step rate bound; None: dt"
    )
    mode: Literal["rti", "converged"] = "rti"
    sqp_max_iter: int = Field(default=10, ge=1, description="linearizations per tick in converged mode")
    sqp_step_tol: float = Field(default=1e-6, gt=0, description="converged when max |step| in (z, u) is below this")
    sqp_cost_tol: float = Field(
        default=0.0,
        ge=0,
        description="also converged after a full step whose nonlinear J matches the QP's prediction to this "
        "fraction (the linearization is exact to tolerance along it); 0: the step test only",
    )
    weight_floor: float = Field(default=0.02, gt=0, le=0.5)
    position_scale: float = Field(default=0.25, gt=0, description="m")
    heading_scale: float = Field(default=0.2, gt=0, description="rad")
    speed_scale: float = Field(default=1.0, gt=0, description="m/s")
    slip_scale: float = Field(default=0.1, gt=0, description="rad")
    tracking_bound_min: float = Field(default=0.2, gt=0, description="cross-track bound at w = 0, m")
    tracking_bound_max: float = Field(default=1.0, gt=0, description="cross-track bound at w = 1, m")
    slack_l1: float = Field(default=100.0, ge=0, description="L1 penalty of the cross-track slack, per m")
    slack_l2: float = Field(default=10.0, gt=0, description="L2 penalty of the cross-track slack, per m^2")
    deadline_s: float | None = Field(default=None, ge=0, description="a tick slower than this falls back")
    failure_limit: int = Field(default=5, ge=1, description="consecutive failures before stop_requested")
    osqp_max_iter: int = Field(default=10000, ge=1)
    # 40: on the bench's closed loops 99 % of ticks converge within 40 iterations and the rest are
    # within rti_max_residual of feasible there (p99 0.59 -> 0.42 ms, the same tracking)
    rti_max_iter: int | None = Field(
        default=40,
        ge=1,
        description="RTI: OSQP iterations per tick when the iterate is then within rti_max_residual of "
        "feasible (real-time iteration: the next tick starts from it); a solve further off goes on to "
        "osqp_max_iter. None: every tick solved to tolerance",
    )
    # 0.003: the predicted plan then meets its bounds to 0.003 (the applied input is projected onto
    # them exactly); 0.001 made the bench's stalled ticks go on (p99 0.67 ms)
    rti_max_residual: float = Field(
        default=0.003, gt=0, description="RTI: the largest primal residual (m, rad, m/s) of an iterate cut short"
    )
    # the QP's variables are steps from the guess: small, so the absolute tolerance governs (scaled units)
    osqp_eps_abs: float = Field(default=1e-4, gt=0)
    osqp_eps_rel: float = Field(default=1e-5, gt=0)
    osqp_polishing: bool = False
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
    osqp_adaptive_rho_interval: int = Field(
        default=25, ge=0, description="iterations between rho updates (each refactors); 0: OSQP's time-based rule"
    )


@dataclass(frozen=True)
class MpcStats:
    """Per-tick statistics."""

    solve_time_s: float  # whole tick: linearize, fill, solve(s)
    qp_iterations: int  # OSQP iterations, summed over the linearizations
    sqp_iterations: int  # QPs solved this tick
    status: str  # OSQP status of the last QP, or why the tick fell back
    cost: float  # J of the returned plan (NaN on fallback)
    max_violation: float  # OSQP primal residual of the last QP (hard constraints), NaN on fallback
    max_slack: float  # largest cross-track bound excess, m
    fallback: bool
    fallback_reason: str | None
    consecutive_failures: int
    stop_requested: bool


@dataclass(frozen=True)
class MpcResult:
    """The first input to apply, the plan and the stats."""

    speed: float  # v, m/s
    slip: float  # omega, rad
    steer: float  # front-wheel angle, rad (slip_to_steer)
    states: FloatArray  # [N + 1, 3] predicted z_0 .. z_N (world frame)
    inputs: FloatArray  # [N, 2] planned u_0 .. u_N-1
    stats: MpcStats

    @property
    def stop_requested(self) -> bool:
        return self.stats.stop_requested

    @property
    def fallback(self) -> bool:
        return self.stats.fallback


@dataclass(frozen=True)
class ProblemData:
    """The nonlinear problem of the last tick (world frame), for reference solvers and costing."""

    z0: FloatArray  # [3]
    z_desired: FloatArray  # [N, 3], heading aligned to z0
    u_desired: FloatArray  # [N, 2]
    q_diag: FloatArray  # [3]
    r_diag: FloatArray  # [2]
    normals: FloatArray  # [N, 2]
    e_max: float
    slack_l1: float
    slack_l2: float
    h: FloatArray  # [3]
    u_prev: FloatArray  # [2]
    u_min: FloatArray  # [2]
    u_max: FloatArray  # [2]
    du_min: FloatArray  # [2] per step
    du_max: FloatArray  # [2]
    du0_min: FloatArray  # [2] first step, against u_prev
    du0_max: FloatArray  # [2]
    dt: float
    cg_to_rear: float

    def rollout(self, inputs: ArrayLike) -> FloatArray:
        """States z_0 .. z_N of the nominal model plus h under `inputs` [N, 2]."""
        u = np.asarray(inputs, dtype=float)
        z = np.empty((u.shape[0] + 1, 3))
        z[0] = self.z0
        for k in range(u.shape[0]):
            v, om = u[k]
            course = z[k, 2] + om
            z[k + 1] = (
                z[k]
                + self.dt * np.array([v * math.cos(course), v * math.sin(course), v * math.sin(om) / self.cg_to_rear])
                + self.h
            )
        return z

    def cost(self, inputs: ArrayLike) -> float:
        """J of the nonlinear problem for `inputs` (slacks at their optimal values)."""
        u = np.asarray(inputs, dtype=float)
        z = self.rollout(u)[1:]
        e = np.abs(np.sum(self.normals * (z[:, :2] - self.z_desired[:, :2]), axis=1))
        s = np.maximum(e - self.e_max, 0.0)
        dz = z - self.z_desired
        du = u - self.u_desired
        return float(
            np.sum(dz**2 * self.q_diag)
            + np.sum(du**2 * self.r_diag)
            + self.slack_l1 * np.sum(s)
            + self.slack_l2 * np.sum(s**2)
        )


def vision_correction(c: float, w: float, k_x: float = 0.0, k_y: float = 0.0, k_rho: float = 0.0) -> FloatArray:
    """The paper's h: c and w times three weighting constants (w shifts position, c corrects heading)."""
    return np.array([k_x * w, k_y * w, k_rho * c])


class Mpc:
    """Sequentially linearized MPC with one OSQP workspace (fixed sparsity, in-place updates)."""

    def __init__(self, params: VehicleParams, settings: MpcSettings | None = None) -> None:
        self.params = params
        self.settings = settings or MpcSettings()
        s = self.settings
        n_h = s.horizon_steps
        self.n_h = n_h
        self.structure: QpStructure = build_structure(n_h)
        st = self.structure
        self._lr = params.cg_to_rear
        self._slip_max = max_slip(params)
        self._u_min = np.array([0.0, -self._slip_max])
        self._u_max = np.array([params.max_speed, self._slip_max])
        slip_rate = params.max_steer_rate * params.cg_to_rear / params.wheelbase
        self._rate_min = np.array([-params.max_decel, -slip_rate])
        self._rate_max = np.array([params.max_accel, slip_rate])
        period = s.control_period if s.control_period is not None else s.dt
        self._du0_min = self._rate_min * period
        self._du0_max = self._rate_max * period
        self._q_unit = np.array([1.0 / s.position_scale**2, 1.0 / s.position_scale**2, 1.0 / s.heading_scale**2])
        self._r_unit = np.array([1.0 / s.speed_scale**2, 1.0 / s.slip_scale**2])

        # constant parts of the bounds
        self._l = np.zeros(st.m)
        self._u = np.zeros(st.m)
        self._l[st.r_inp : st.r_rate] = np.tile(self._u_min, n_h)
        self._u[st.r_inp : st.r_rate] = np.tile(self._u_max, n_h)
        self._l[st.r_rate + 2 : st.r_trk] = np.tile(self._rate_min * s.dt, n_h - 1)
        self._u[st.r_rate + 2 : st.r_trk] = np.tile(self._rate_max * s.dt, n_h - 1)
        self._l[st.r_trk : st.r_slk : 2] = -_INF
        self._u[st.r_trk + 1 : st.r_slk : 2] = _INF
        self._l[st.r_slk :] = 0.0
        self._u[st.r_slk :] = _INF
        self._q = np.zeros(st.n)
        self._q[st.isl :] = s.slack_l1
        self._px = np.empty(st.n)
        self._px[st.isl :] = 2.0 * s.slack_l2
        self._ax = st.a_data.copy()

        self._solver: osqp.OSQP | None = None
        self._prev_states: FloatArray | None = None  # [N + 1, 3] world frame
        self._prev_inputs: FloatArray | None = None  # [N, 2]
        self._u_last = np.zeros(2)
        self._failures = 0
        self._problem_args: tuple[Any, ...] | None = None
        self._steer_ratio = params.wheelbase / params.cg_to_rear
        # views into the QP vectors, filled in place each tick
        self._px_z = self._px[st.iz : st.iu].reshape(n_h, 3)
        self._px_u = self._px[st.iu : st.isl].reshape(n_h, 2)
        self._q_z = self._q[st.iz : st.iu].reshape(n_h, 3)
        self._q_u = self._q[st.iu : st.isl].reshape(n_h, 2)
        self._u_trk = self._u[st.r_trk : st.r_slk : 2]
        self._l_trk = self._l[st.r_trk + 1 : st.r_slk : 2]
        # the scaled copies OSQP sees (see QpScaling), and the rows whose bounds are infinite
        self._scaling: QpScaling | None = None
        self._ax_s = np.empty_like(self._ax)
        self._px_s = np.empty_like(self._px)
        self._q_s = np.empty_like(self._q)
        self._l_s = np.empty_like(self._l)
        self._u_s = np.empty_like(self._u)
        self._l_fin = self._l > -_INF
        self._u_fin = self._u < _INF
        self._l_s[~self._l_fin] = -_INF
        self._u_s[~self._u_fin] = _INF
        # the dual of the shifted plan: every row block moves one step earlier, the last step repeats
        shift = []
        for r0, size in ((st.r_dyn, 3), (st.r_inp, 2), (st.r_rate, 2), (st.r_trk, 2), (st.r_slk, 1)):
            k_next = np.minimum(np.arange(n_h) + 1, n_h - 1)
            shift.append((r0 + size * k_next[:, None] + np.arange(size)).ravel())
        self._dual_shift = np.concatenate(shift)
        self._y_prev: FloatArray | None = None  # the last solution's dual, physical rows
        # the linearization's gather maps (see _linearize): varying entries of A and the affine term
        self._trig_arg = np.empty((4, n_h))
        self._lin_terms = np.empty((8, n_h))
        self._trig_fac = np.array([s.dt, s.dt, s.dt / self._lr, s.dt / self._lr])[:, None]
        k_all = np.arange(n_h)
        # B_k in B_ROWS/B_COLS order: dt cc, -dt v sc, dt sc, dt v cc, dt so / lr, dt v co / lr
        b_src = np.array([0, 5, 1, 4, 2, 7])[None, :] * n_h + k_all[:, None]
        b_sign = np.tile([1.0, -1.0, 1.0, 1.0, 1.0, 1.0], n_h)
        # A_k (k >= 1), entries (0, 2) = -dt v sc and (1, 2) = dt v cc (the diagonal ones are constant)
        a_src = np.array([5, 4])[None, :] * n_h + k_all[1:, None]
        a_sign = np.tile([-1.0, 1.0], n_h - 1)
        a_pos = st.a_pos_a.reshape(n_h - 1, 5)[:, 3:]
        self._var_src = np.concatenate((b_src.ravel(), a_src.ravel()))
        self._var_sign = np.concatenate((b_sign, a_sign))
        self._var_pos = np.concatenate((st.a_pos_b, a_pos.ravel()))
        # the normals' entries of A in a_pos_n order (k, side, x|y): (-sin, cos) twice per step
        self._head_arg = np.empty((2, n_h))
        self._nrm_src = (np.array([0, 1, 0, 1])[None, :] * n_h + k_all[:, None]).ravel()
        self._nrm_sign = np.tile([-1.0, 1.0, -1.0, 1.0], n_h)
        self._q2_z = np.zeros(3)  # 2 Q and 2 R of the weights OSQP holds
        self._q2_u = np.zeros(2)
        self._e_max = 0.0
        self._err: tuple[FloatArray, FloatArray] = (np.zeros((n_h, 3)), np.zeros((n_h, 2)))
        # the bounds as steps from the guess: constant templates minus the guess, into views of l and u
        self._u_min_t = np.tile(self._u_min, (n_h, 1))
        self._u_max_t = np.tile(self._u_max, (n_h, 1))
        self._rate_lo_t = np.tile(self._rate_min * s.dt, (n_h, 1))
        self._rate_hi_t = np.tile(self._rate_max * s.dt, (n_h, 1))
        self._rate_lo_t[0] = self._du0_min
        self._rate_hi_t[0] = self._du0_max
        self._l_inp = self._l[st.r_inp : st.r_rate].reshape(n_h, 2)
        self._u_inp = self._u[st.r_inp : st.r_rate].reshape(n_h, 2)
        self._l_rate = self._l[st.r_rate : st.r_trk].reshape(n_h, 2)
        self._u_rate = self._u[st.r_rate : st.r_trk].reshape(n_h, 2)
        self._dub = np.empty((n_h, 2))
        self._zero3 = np.zeros(3)  # h when none is given (never written)
        self._x_ws = np.zeros(st.n)
        self._w_pushed = math.nan  # the w whose weights OSQP holds
        self._e_inv = np.ones(st.m)
        self._e_min_inv = 1.0
        self._qp_iters = 0
        self._qp_failure = ""
        self._info: Any = None

    # ------------------------------------------------------------------ public

    def reset(self, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        """Forget the previous plan and set the last applied command."""
        self._prev_states = None
        self._prev_inputs = None
        self._y_prev = None
        self._u_last = np.asarray(u_prev, dtype=float).reshape(2).copy()
        self._failures = 0

    def step(
        self,
        state: ArrayLike,
        desired: ArrayLike,
        w: float = 1.0,
        h: ArrayLike | None = None,
        u_prev: ArrayLike | None = None,
        u_desired: ArrayLike | None = None,
    ) -> MpcResult:
        """One control tick.

        state: z = (x, y, rho); desired: [N, 3] desired states at t + dt .. t + N dt; w: the
        traversable width in [0, 1] (vision output); h: the vision dynamics correction added to each
        step (default zero); u_prev: the last applied command (default: this MPC's last output);
        u_desired: feed-forward inputs [N, 2] (default: derived from `desired`).
        """
        t0 = time.perf_counter()
        try:
            if u_prev is not None:
                up = np.asarray(u_prev, dtype=float).reshape(2)
                if np.all(np.isfinite(up)):
                    self._u_last = up.copy()
            # copies: the tick keeps them (last_problem) and must not alias the caller's arrays
            z0 = np.array(state, dtype=float).reshape(3)
            zd = np.asarray(desired, dtype=float)
            if zd.shape != (self.n_h, 3):
                return self._fallback(t0, f"desired trajectory has shape {zd.shape}, want {(self.n_h, 3)}", None)
            hv = self._zero3 if h is None else np.array(h, dtype=float).reshape(3)
            wf = float(w)
            ud_in = None if u_desired is None else np.array(u_desired, dtype=float).reshape(self.n_h, 2)
            # a sum is NaN or inf whenever an element is
            finite = (
                math.isfinite(float(z0.sum()))
                and math.isfinite(float(zd.sum()))
                and math.isfinite(float(hv.sum()))
                and math.isfinite(wf)
                and (ud_in is None or math.isfinite(float(ud_in.sum())))
            )
            if not finite:
                return self._fallback(t0, "non-finite input", z0 if math.isfinite(float(z0.sum())) else None)
            return self._solve(t0, z0, zd, min(max(wf, 0.0), 1.0), hv, ud_in)
        except Exception as exc:  # never raise into the control loop
            return self._fallback(t0, f"error: {exc!r}", None)

    # ------------------------------------------------------------------ internals

    def _feed_forward(self, zd: FloatArray) -> FloatArray:
        """u_d from the desired trajectory: speed from point spacing, slip from heading change."""
        dt = self.settings.dt
        d = zd[1:] - zd[:-1]
        ud = np.empty((self.n_h, 2))
        v = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) / dt
        ratio = (self._lr / dt) * d[:, 2] / np.maximum(v, 1e-6)
        ud[1:, 0] = v
        ud[1:, 1] = np.arcsin(np.minimum(np.maximum(ratio, -1.0), 1.0))
        ud[0] = ud[1]
        # np.clip costs several times more than these two (Python-level argument handling)
        np.maximum(ud, self._u_min, out=ud)
        np.minimum(ud, self._u_max, out=ud)
        return ud

    def _setup(self) -> osqp.OSQP:
        s = self.settings
        st = self.structure
        if s.qp_scaling == "fixed":
            self._scaling = ruiz_scaling(st, self._px, self._ax, self._q, s.qp_scaling_iterations)
        else:
            one = np.ones(st.n)
            self._scaling = QpScaling(d=one, e=np.ones(st.m), c=1.0, a_fac=np.ones(self._ax.size), p_fac=one, q_fac=one)
        self._e_inv = 1.0 / self._scaling.e
        self._e_min_inv = float(self._e_inv.max())
        self._scale(weights=True)
        solver = osqp.OSQP()
        extra = {"time_limit": s.deadline_s} if s.deadline_s else {}
        solver.setup(
            st.p_matrix(self._px_s),
            self._q_s,
            st.a_matrix(self._ax_s),
            self._l_s,
            self._u_s,
            verbose=False,
            warm_starting=True,
            polishing=s.osqp_polishing,
            eps_abs=s.osqp_eps_abs,
            eps_rel=s.osqp_eps_rel,
            max_iter=self._iteration_cap(),
            check_termination=s.osqp_check_termination,
            check_dualgap=s.osqp_check_dualgap,
            scaling=10 if s.qp_scaling == "osqp" else 0,
            rho=s.osqp_rho,
            adaptive_rho_interval=s.osqp_adaptive_rho_interval,
            **extra,
        )
        return solver

    def _cut_short(self, info: Any) -> bool:
        """The solve stopped at RTI's iteration cap (not at osqp_max_iter itself)."""
        return bool(info.status_val == _OSQP_MAX_ITER_REACHED and self._iteration_cap() < self.settings.osqp_max_iter)

    def _iteration_cap(self) -> int:
        """OSQP's max_iter per solve: RTI's cap when set (never above osqp_max_iter), else osqp_max_iter."""
        s = self.settings
        if s.mode == "rti" and s.rti_max_iter is not None:
            return min(s.rti_max_iter, s.osqp_max_iter)
        return s.osqp_max_iter

    def _scale(self, weights: bool) -> None:
        """Fill the scaled copies OSQP sees from the physical QP data (P's diagonal only when asked)."""
        sc = self._scaling
        assert sc is not None
        np.multiply(self._ax, sc.a_fac, out=self._ax_s)
        # the infinite bounds keep the -inf / +inf written at set-up
        np.multiply(self._l, sc.e, out=self._l_s, where=self._l_fin)
        np.multiply(self._u, sc.e, out=self._u_s, where=self._u_fin)
        np.multiply(self._q, sc.q_fac, out=self._q_s)
        if weights:
            np.multiply(self._px, sc.p_fac, out=self._px_s)

    def _linearize(self, zbar: FloatArray, ubar: FloatArray, hv: FloatArray) -> None:
        """Fill the dynamics entries of A and the dynamics bounds about the guess (zbar_0 = z_0).

        The QP's variables are the steps dz, du from the guess: A_k dz_k + B_k du_k - dz_k+1 = -d_k,
        d_k = f(zbar_k, ubar_k) + h - zbar_k+1 the guess's defect (dz_0 = 0). Few, fused numpy calls
        (each costs microseconds here, whatever its size): one sine call gives every trigonometric
        term, one gather every varying entry of A.
        """
        st = self.structure
        om = ubar[:, 1]
        arg = self._trig_arg  # rows: course + pi/2, course, omega, omega + pi/2
        np.add(zbar[:-1, 2], om, out=arg[1])
        arg[2] = om
        arg[0] = arg[1]
        arg[3] = om
        arg[0::3] += 0.5 * math.pi
        m8 = self._lin_terms  # rows: dt cc, dt sc, dt so / lr, dt co / lr, then the same times v
        np.multiply(np.sin(arg), self._trig_fac, out=m8[:4])
        np.multiply(m8[:4], ubar[:, 0], out=m8[4:])
        vals = m8.ravel()[self._var_src]
        vals *= self._var_sign
        self._ax[self._var_pos] = vals
        # -d_k = zbar_k+1 - zbar_k - h - dt (v cc, v sc, v so / lr)
        rhs = zbar[1:] - zbar[:-1]
        rhs -= hv
        rhs -= m8[4:7].T
        flat = rhs.ravel()
        self._l[st.r_dyn : st.r_inp] = flat
        self._u[st.r_dyn : st.r_inp] = flat

    def _bounds(self, zbar: FloatArray, ubar: FloatArray, zd: FloatArray, ud: FloatArray, sin_cos: FloatArray) -> None:
        """The cost's linear term and the input, rate and tracking bounds, shifted to steps from the guess."""
        st = self.structure
        ez = zbar[1:] - zd  # the guess's state error
        eu = ubar - ud
        np.multiply(ez, self._q2_z, out=self._q_z)
        np.multiply(eu, self._q2_u, out=self._q_u)
        self._err = (ez, eu)
        np.subtract(self._u_min_t, ubar, out=self._l_inp)
        np.subtract(self._u_max_t, ubar, out=self._u_inp)
        # rates: du_min <= (ubar_k + du_k) - (ubar_k-1 + du_k-1); k = 0 against the last applied command
        dub = self._dub
        dub[0] = ubar[0]
        dub[0] -= self._u_last
        np.subtract(ubar[1:], ubar[:-1], out=dub[1:])
        np.subtract(self._rate_lo_t, dub, out=self._l_rate)
        np.subtract(self._rate_hi_t, dub, out=self._u_rate)
        # tracking: n . (zbar_k + dz_k - p_d,k) within +-(e_max + s_k)
        npd = sin_cos[0] * ez[:, 0]
        npd -= sin_cos[1] * ez[:, 1]  # n . (p_d - pbar) with n = (-sin, cos)
        np.add(npd, self._e_max, out=self._u_trk)
        np.subtract(npd, self._e_max, out=self._l_trk)
        # the warm start's slack: the guess's excess over the bound (zero steps leave it there)
        np.subtract(np.abs(npd), self._e_max, out=self._x_ws[st.isl :])
        np.maximum(self._x_ws[st.isl :], 0.0, out=self._x_ws[st.isl :])

    def _guess(self, z0: FloatArray, ud: FloatArray, hv: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The linearization trajectory (world frame): the shifted previous plan, else a rollout of u_d."""
        if self._prev_states is not None and self._prev_inputs is not None:
            zbar, ubar = self._shifted()
            turns = round((float(z0[2]) - float(zbar[0, 2])) / (2.0 * math.pi))
            if turns:
                zbar[:, 2] += 2.0 * math.pi * turns
            zbar[0] = z0
            return zbar, ubar
        ubar = ud.copy()
        return self._rollout(z0, ubar, hv), ubar

    def _shifted(self) -> tuple[FloatArray, FloatArray]:
        """The previous plan one step on; its last input is held for one more step."""
        assert self._prev_states is not None and self._prev_inputs is not None
        zp, up = self._prev_states, self._prev_inputs
        dt, lr = self.settings.dt, self._lr
        ubar = np.empty_like(up)
        ubar[:-1] = up[1:]
        ubar[-1] = up[-1]
        zbar = np.empty_like(zp)
        zbar[:-1] = zp[1:]
        v, om = up[-1].tolist()
        x, y, rho = zp[-1].tolist()
        course = rho + om
        zbar[-1] = (x + dt * v * math.cos(course), y + dt * v * math.sin(course), rho + dt * v * math.sin(om) / lr)
        return zbar, ubar

    def _solve(
        self, t0: float, z0: FloatArray, zd_world: FloatArray, w: float, hv: FloatArray, ud_in: FloatArray | None
    ) -> MpcResult:
        s = self.settings
        st = self.structure
        n_h = self.n_h
        z0r = float(z0[2])
        zd = zd_world.copy()
        head = zd[:, 2]
        if float(head.max() - head.min()) > math.pi and float(np.abs(head[1:] - head[:-1]).max()) > math.pi:
            zd[:, 2] = align_heading(head, z0r)
        else:  # already unwrapped (the usual case): shift by 2 pi k only
            turns = round((z0r - float(head[0])) / (2.0 * math.pi))
            if turns:
                head += 2.0 * math.pi * turns
        ud = self._feed_forward(zd) if ud_in is None else ud_in
        zbar, ubar = self._guess(z0, ud, hv)

        # cost: P = 2 diag(Q, R, l2) (refilled only when w changes), q = 2 Q (zbar - z_d), 2 R (ubar - u_d), l1
        qd = max(w, s.weight_floor) * self._q_unit
        rd = max(1.0 - w, s.weight_floor) * self._r_unit
        new_weights = w != self._w_pushed
        if new_weights:
            self._px_z[:] = 2.0 * qd
            self._px_u[:] = 2.0 * rd
            self._q2_z = 2.0 * qd
            self._q2_u = 2.0 * rd
        # tracking bounds: normal n = (-sin, cos) of the desired heading at each point
        arg = self._head_arg
        arg[0] = head
        np.add(head, 0.5 * math.pi, out=arg[1])
        sin_cos = np.sin(arg)  # rows: sin, cos of the desired heading
        self._ax[st.a_pos_n] = sin_cos.ravel()[self._nrm_src] * self._nrm_sign
        e_max = s.tracking_bound_min + w * (s.tracking_bound_max - s.tracking_bound_min)
        self._e_max = e_max
        u_last = self._u_last
        self._problem_args = (z0, zd, ud, qd, rd, sin_cos, e_max, hv, u_last)

        x = self._x_ws  # zero steps from the guess; _bounds sets the slack
        if s.mode == "rti":
            self._linearize(zbar, ubar, hv)
            self._bounds(zbar, ubar, zd, ud, sin_cos)
            x_new = self._qp(x, first=True, new_weights=new_weights)
            if x_new is None:
                return self._fallback(t0, self._qp_failure, z0, self._qp_iters, 1)
            qp_iters, n_sqp = self._qp_iters, 1
            sc = self._scaling
            assert sc is not None
            cost = float(self._info.obj_val) / sc.c + self._quadratic_constant()
            zbar[1:] += x_new[st.iz : st.iu].reshape(n_h, 3)
            ubar += x_new[st.iu : st.isl].reshape(n_h, 2)
            slack = x_new[st.isl :]
        else:
            nrm = np.stack((-sin_cos[0], sin_cos[1]), axis=1)
            zbar, ubar, slack, qp_iters, n_sqp, failure = self._sqp(
                x, zbar, ubar, hv, zd, ud, qd, rd, nrm, e_max, new_weights, sin_cos
            )
            if failure is not None:
                return self._fallback(t0, failure, z0, qp_iters, n_sqp)
            dz = zbar[1:] - zd
            du = ubar - ud
            cost = float(
                (dz * dz * qd).sum()
                + (du * du * rd).sum()
                + s.slack_l1 * slack.sum()
                + s.slack_l2 * (slack * slack).sum()
            )
        info = self._info
        self._w_pushed = w
        status = str(info.status)
        sc = self._scaling
        assert sc is not None
        # OSQP's residual is in the scaled rows: |r| <= |E r| / min(E)
        prim_res = float(info.prim_res) * self._e_min_inv

        elapsed = time.perf_counter() - t0
        if s.deadline_s is not None and elapsed > s.deadline_s:
            return self._fallback(
                t0, f"deadline: {elapsed * 1e3:.3f} ms > {s.deadline_s * 1e3:.3f} ms", z0, qp_iters, n_sqp
            )

        states = zbar
        inputs = ubar
        # OSQP meets the bounds to its tolerance: project the applied input exactly onto them
        v0, o0 = inputs[0].tolist()
        ul_v, ul_o = u_last.tolist()
        lo, hi = self._du0_min, self._du0_max
        v0 = min(max(v0, ul_v + lo[0], self._u_min[0]), ul_v + hi[0], self._u_max[0])
        o0 = min(max(o0, ul_o + lo[1], self._u_min[1]), ul_o + hi[1], self._u_max[1])
        inputs[0] = (v0, o0)
        self._prev_states = states
        self._prev_inputs = inputs
        self._u_last = np.array((v0, o0))
        self._failures = 0
        stats = MpcStats(
            solve_time_s=time.perf_counter() - t0,
            qp_iterations=qp_iters,
            sqp_iterations=n_sqp,
            status=status,
            cost=cost,
            max_violation=prim_res,
            max_slack=max(float(slack.max()), 0.0),
            fallback=False,
            fallback_reason=None,
            consecutive_failures=0,
            stop_requested=False,
        )
        return MpcResult(
            speed=v0,
            slip=o0,
            steer=math.atan(self._steer_ratio * math.tan(o0)),
            states=states,
            inputs=inputs,
            stats=stats,
        )

    def _qp(self, x: FloatArray, first: bool, new_weights: bool) -> FloatArray | None:
        """Push the filled QP to OSQP, solve it from x (and the shifted dual), return its solution.

        None on failure (the reason in self._qp_failure). Iterations in self._qp_iters, info in self._info.
        """
        s = self.settings
        if self._solver is None:
            self._solver = self._setup()
        else:
            # q moves with the guess in every QP (steps from it); P only with w
            push_p = first and new_weights
            self._scale(weights=push_p)
            ext = self._solver._solver
            ext.update_data_vec(q=self._q_s, l=self._l_s, u=self._u_s)
            ext.update_data_mat(P_x=self._px_s if push_p else None, P_i=None, A_x=self._ax_s, A_i=None)
        ext = self._solver._solver
        sc = self._scaling
        assert sc is not None
        if first and s.warm_start_dual and self._y_prev is not None:
            ext.warm_start(x / sc.d, self._y_prev[self._dual_shift] * self._e_inv)
        else:
            ext.warm_start(x / sc.d, None)
        ext.solve()
        info = ext.info
        iters = int(info.iter)
        cap = self._iteration_cap()
        if self._cut_short(info) and float(info.prim_res) * self._e_min_inv > s.rti_max_residual:
            # RTI's cap cut a solve that is still far from feasible (a jump of the reference, a start
            # far off the path): go on from its iterate (OSQP warm-starts from it) to osqp_max_iter
            self._solver.update_settings(max_iter=s.osqp_max_iter - cap)
            ext.solve()
            self._solver.update_settings(max_iter=cap)
            info = ext.info
            iters += int(info.iter)
        self._info = info
        self._qp_iters = iters
        sol = ext.solution
        x_new: FloatArray = sol.x * sc.d
        if info.status_val == _OSQP_SIGINT:
            signal.raise_signal(signal.SIGINT)
        accepted = self._cut_short(info) and float(info.prim_res) * self._e_min_inv <= s.rti_max_residual
        if info.status_val not in (_OSQP_SOLVED, _OSQP_SOLVED_INACCURATE) and not accepted:
            self._qp_failure = f"osqp status {info.status}"
            return None
        if not math.isfinite(float(x_new.sum())):
            self._qp_failure = "non-finite solution"
            return None
        if s.warm_start_dual:
            self._y_prev = sol.y * sc.e
        return x_new

    def _sqp(
        self,
        x: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        hv: FloatArray,
        zd: FloatArray,
        ud: FloatArray,
        qd: FloatArray,
        rd: FloatArray,
        nrm: FloatArray,
        e_max: float,
        new_weights: bool,
        sin_cos: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray, int, int, str | None]:
        """Converged mode: damped SQP on the inputs from a rollout of the guess.

        Each QP gives a step on the inputs; it is halved until the nonlinear cost (states from a
        rollout, so the iterate stays dynamically feasible) does not increase.
        Returns (states, inputs, slack, QP iterations, QPs, failure reason or None).
        """
        s = self.settings
        st = self.structure
        n_h = self.n_h
        zbar = self._rollout(zbar[0], ubar, hv)
        merit = self._merit(zbar, ubar, zd, ud, qd, rd, nrm, e_max)
        qp_iters = 0
        n_sqp = 0
        slack = np.zeros(n_h)
        for it in range(s.sqp_max_iter):
            self._linearize(zbar, ubar, hv)
            self._bounds(zbar, ubar, zd, ud, sin_cos)
            x_new = self._qp(x, first=it == 0, new_weights=new_weights)
            n_sqp += 1
            qp_iters += self._qp_iters
            if x_new is None:
                return zbar, ubar, slack, qp_iters, n_sqp, self._qp_failure
            direction = x_new[st.iu : st.isl].reshape(n_h, 2)
            sc = self._scaling
            assert sc is not None
            j_model = float(self._info.obj_val) / sc.c + self._quadratic_constant()  # the QP's J of its step
            alpha = 1.0
            for _ in range(10):
                u_try = ubar + alpha * direction
                z_try = self._rollout(zbar[0], u_try, hv)
                c_try = self._merit(z_try, u_try, zd, ud, qd, rd, nrm, e_max)
                if c_try <= merit + 1e-12 * abs(merit):
                    break
                alpha *= 0.5
            else:
                break  # no descent along the QP direction: the guess is already optimal to tolerance
            step_size = alpha * float(np.abs(direction).max())
            zbar, ubar, merit = z_try, u_try, c_try
            e = np.abs(nrm[:, 0] * (zbar[1:, 0] - zd[:, 0]) + nrm[:, 1] * (zbar[1:, 1] - zd[:, 1]))
            slack = np.maximum(e - e_max, 0.0)
            # the full step landed where the QP predicted: the linearization is exact to tolerance there
            if step_size < s.sqp_step_tol or (alpha == 1.0 and abs(merit - j_model) <= s.sqp_cost_tol * merit):
                break
        return zbar, ubar, slack, qp_iters, n_sqp, None

    def _quadratic_constant(self) -> float:
        """What the QP's objective leaves out: sum Q ez^2 + R eu^2 of the guess (= q' e / 2)."""
        st = self.structure
        ez, eu = self._err
        return 0.5 * (
            float(np.dot(self._q[st.iz : st.iu], ez.ravel())) + float(np.dot(self._q[st.iu : st.isl], eu.ravel()))
        )

    def _rollout(self, z0: FloatArray, u: FloatArray, hv: FloatArray) -> FloatArray:
        """z_0 .. z_N of the nominal model plus h under inputs u [N, 2].

        Vectorized: the heading rate does not depend on the state, so the headings are a cumulative
        sum, and then so are the positions (the same explicit Euler steps as vehicle.model.step).
        """
        dt = self.settings.dt
        n = u.shape[0]
        out = np.empty((n + 1, 3))
        out[0] = z0
        v = u[:, 0]
        om = u[:, 1]
        # rows: dt v sin(om) / lr + h_rho, then dt v cos(course) + h_x, dt v sin(course) + h_y
        np.cumsum(v * np.sin(om) * (dt / self._lr) + hv[2], out=out[1:, 2])
        out[1:, 2] += z0[2]
        ang = np.empty((2, n))
        np.add(out[:-1, 2], om, out=ang[0])
        np.add(ang[0], 0.5 * math.pi, out=ang[1])
        sc = np.sin(ang)  # sin, cos of the course
        sc *= dt * v
        np.cumsum(sc[1] + hv[0], out=out[1:, 0])
        np.cumsum(sc[0] + hv[1], out=out[1:, 1])
        out[1:, 0] += z0[0]
        out[1:, 1] += z0[1]
        return out

    def _merit(
        self,
        z: FloatArray,
        u: FloatArray,
        zd: FloatArray,
        ud: FloatArray,
        qd: FloatArray,
        rd: FloatArray,
        nrm: FloatArray,
        e_max: float,
    ) -> float:
        """J of a dynamically feasible trajectory, slacks at their optimal values."""
        s = self.settings
        dz = z[1:] - zd
        du = u - ud
        e = np.abs(nrm[:, 0] * dz[:, 0] + nrm[:, 1] * dz[:, 1])
        sl = np.maximum(e - e_max, 0.0)
        return float((dz * dz * qd).sum() + (du * du * rd).sum() + s.slack_l1 * sl.sum() + s.slack_l2 * (sl * sl).sum())

    @property
    def last_problem(self) -> ProblemData | None:
        """The nonlinear problem of the last tick that reached the solver (None before one did)."""
        if self._problem_args is None:
            return None
        z0, zd, ud, qd, rd, sin_cos, e_max, hv, u_prev = self._problem_args
        s = self.settings
        # the tick's arrays are its own (fresh each tick, never written after it): no copies, except
        # the shared zero h
        return ProblemData(
            z0=z0,
            z_desired=zd,
            u_desired=ud,
            q_diag=qd,
            r_diag=rd,
            normals=np.stack((-sin_cos[0], sin_cos[1]), axis=1),
            e_max=e_max,
            slack_l1=s.slack_l1,
            slack_l2=s.slack_l2,
            h=hv.copy() if hv is self._zero3 else hv,
            u_prev=u_prev,
            u_min=self._u_min.copy(),
            u_max=self._u_max.copy(),
            du_min=self._rate_min * s.dt,
            du_max=self._rate_max * s.dt,
            du0_min=self._du0_min.copy(),
            du0_max=self._du0_max.copy(),
            dt=s.dt,
            cg_to_rear=self._lr,
        )

    def _fallback(self, t0: float, reason: str, z0: FloatArray | None, qp_iters: int = 0, n_sqp: int = 0) -> MpcResult:
        """The shifted previous plan (or the last command held), clipped to the bounds and rates."""
        self._failures += 1
        if self._prev_states is not None and self._prev_inputs is not None:
            states, inputs = self._shifted()
            if z0 is not None:
                states[:, 2] += 2.0 * math.pi * round((z0[2] - states[0, 2]) / (2.0 * math.pi))
                states[0] = z0
        else:
            inputs = np.tile(self._u_last, (self.n_h, 1))
            states = np.tile(z0 if z0 is not None else np.zeros(3), (self.n_h + 1, 1))
        u0 = np.clip(inputs[0], self._u_last + self._du0_min, self._u_last + self._du0_max)
        u0 = np.clip(u0, self._u_min, self._u_max)
        if not np.all(np.isfinite(u0)):
            u0 = np.zeros(2)
        inputs[0] = u0
        self._prev_states = states
        self._prev_inputs = inputs
        self._y_prev = None
        self._u_last = u0.copy()
        stop = self._failures >= self.settings.failure_limit
        stats = MpcStats(
            solve_time_s=time.perf_counter() - t0,
            qp_iterations=qp_iters,
            sqp_iterations=n_sqp,
            status=reason,
            cost=math.nan,
            max_violation=math.nan,
            max_slack=math.nan,
            fallback=True,
            fallback_reason=reason,
            consecutive_failures=self._failures,
            stop_requested=stop,
        )
        return MpcResult(
            speed=float(u0[0]),
            slip=float(u0[1]),
            steer=float(slip_to_steer(u0[1], self.params)),
            states=states,
            inputs=inputs,
            stats=stats,
        )
