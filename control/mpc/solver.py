"""The paper's constrained NMPC as a sequentially linearized MPC solved by OSQP.

Problem (per tick, horizon N steps of dt):

    min  sum_k (z_d,k - z_k)^T Q (z_d,k - z_k) + (u_k - u_d,k)^T R (u_k - u_d,k) + l1 s_k + l2 s_k^2
    s.t. z_0 = current state
         z_k+1 = f(z_k, u_k) + h                  (nominal kinematic model, vision correction h)
         0 <= v_k <= max_speed, |omega_k| <= max_slip
         rate bounds on u_k - u_k-1 (k = 0 against the last applied command, over the mean of the
         command ramp within the first step: (dt + control_period) / 2 of rate; the applied
         command itself moves one control_period of rate)
         |n_k . (p_k - p_d,k)| <= e_max + s_k, s_k >= 0   (soft cross-track bound)

f is linearized about a guess trajectory (zbar, ubar) and the QP is solved by OSQP. Its variables
are the steps from the guess (dz_k+1 = A_k dz_k + B_k du_k - d_k, d_k the guess's defect), so they
are small whatever the speed and position and OSQP's absolute tolerance is the one that matters.
RTI mode (default) solves one QP per tick about the previous solution shifted by one step. A start
further than `replan_distance` / `replan_heading` from where that plan has the car (a pose jump) is
solved as a first tick, about a rollout of u_d and without the old dual (`replans` counts them):
linearized about another place and heading, the QP took OSQP thousands of iterations.
Converged mode re-linearizes (SQP) until the input step is below `sqp_step_tol` (or, with
`sqp_cost_tol`, a full step lands where the QP predicted): each QP gives a direction on the inputs,
the step is halved until the nonlinear cost (states from a rollout, so the iterate stays dynamically
feasible) does not increase; without such globalization the full-step SQP oscillated on
passenger-car instances.

Speed (a tick is ~0.1-0.2 ms; every numpy call or Python line costs ~1-2 us on this host whatever
its size, so the work between OSQP's calls is compiled): the QP is scaled once at set-up
(`QpScaling`, Ruiz as OSQP does it) and OSQP's own scaling is off, because OSQP re-equilibrates on
every matrix update, about half of the tick; the linearization, the fill of the QP's data, the
rollouts and the costs are compiled loops (`control.mpc.kernels`, numba), a few calls per tick on
preallocated arrays; OSQP starts from the shifted primal and dual; rho adapts on a fixed iteration
interval (OSQP's default rule is time-based, so not reproducible); OSQP 1.x's duality-gap
termination test is off (see `osqp_check_dualgap`); converged mode relaxes ADMM less (`osqp_alpha`).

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

The safety envelope's speed caps (vehicle.steer_caps: |delta| <= atan(a L / v^2), |d delta/dt| <=
j L / v^2, the preset's max_lateral_accel / max_lateral_jerk) bound the plan too, so that where they
bind the envelope does not override it: step k's |omega_k| and omega rate are bounded by the caps
converted to slip at the faster end of the step along the linearization, max(vbar_k-1, vbar_k)
(cap_kernels.cap_bounds, every linearization), and the applied input by those at the faster of the last
and the applied speed (the envelope's own rule). A slip already beyond the cap (the speed rose)
keeps the QP feasible: the range admits the return at the rate limit. Without caps in the preset
the bounds are the fixed ones above, bit for bit.

Pure computation: no I/O, no asyncio. `Mpc.step` never raises: bad input, a failed, non-finite or
late solve gives the shifted previous solution (fallback=True), and after `failure_limit`
consecutive failures the result asks for a stop (stop_requested=True).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.mpc import cap_kernels
from control.mpc import kernels as kern
from control.mpc.result import MpcResult, MpcStats, ProblemData
from control.mpc.settings import MpcSettings
from control.mpc.workspace import OsqpWorkspace
from control.reference import align_heading
from vehicle.model import slip_to_steer
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]


def vision_correction(c: float, w: float, k_x: float = 0.0, k_y: float = 0.0, k_rho: float = 0.0) -> FloatArray:
    """The paper's h: c and w times three weighting constants (w shifts position, c corrects heading)."""
    return np.array([k_x * w, k_y * w, k_rho * c])


class Mpc(OsqpWorkspace):
    """Sequentially linearized MPC with one OSQP workspace (fixed sparsity, in-place updates)."""

    def __init__(self, params: VehicleParams, settings: MpcSettings | None = None) -> None:
        super().__init__(params, settings)
        s = self.settings
        n_h = self.n_h
        self._q_unit = np.array([1.0 / s.position_scale**2, 1.0 / s.position_scale**2, 1.0 / s.heading_scale**2])
        self._r_unit = np.array([1.0 / s.speed_scale**2, 1.0 / s.slip_scale**2])
        self._prev_states: FloatArray | None = None  # [N + 1, 3] world frame
        self._prev_inputs: FloatArray | None = None  # [N, 2]
        self._failures = 0
        self.replans = 0  # ticks whose start jumped off the previous plan (replan_distance): solved afresh
        self._problem_args: tuple[Any, ...] | None = None
        self._steer_ratio = params.wheelbase / params.cg_to_rear
        self._no_states = np.empty((0, 3))  # "no previous plan" for tick_setup
        self._no_inputs = np.empty((0, 2))
        self._zero_steps = np.zeros(2 * n_h)  # a trial step of length 0: the rollout of the guess itself
        # the applied input's bounds as floats: rate of the first step (against the last command), range
        self._first_bounds = tuple(np.concatenate((self._du0_min, self._du0_max, self._u_min, self._u_max)).tolist())
        self._qd = self._q_unit
        self._rd = self._r_unit
        self._zero3 = np.zeros(3)  # h when none is given (never written)
        self._w_pushed = math.nan  # the w whose weights OSQP holds
        load_kernels(params)

    # ------------------------------------------------------------------ public

    def reset(self, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        """Forget the previous plan and set the last applied command."""
        self._prev_states = None
        self._prev_inputs = None
        self._have_dual = False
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
                if kern.all_finite(up):
                    self._u_last = up.copy()
            # copies: the tick keeps them (last_problem) and must not alias the caller's arrays
            z0 = np.array(state, dtype=float).reshape(3)
            zd = np.asarray(desired, dtype=float)
            if zd.shape != (self.n_h, 3):
                return self._fallback(t0, f"desired trajectory has shape {zd.shape}, want {(self.n_h, 3)}", None)
            hv = self._zero3 if h is None else np.array(h, dtype=float).reshape(3)
            wf = float(w)
            ud_in = None if u_desired is None else np.array(u_desired, dtype=float).reshape(self.n_h, 2)
            finite = (
                kern.all_finite(z0)
                and kern.all_finite(zd)
                and kern.all_finite(hv)
                and math.isfinite(wf)
                and (ud_in is None or kern.all_finite(ud_in))
            )
            if not finite:
                return self._fallback(t0, "non-finite input", z0 if kern.all_finite(z0) else None)
            return self._solve(t0, z0, zd, min(max(wf, 0.0), 1.0), hv, ud_in)
        except Exception as exc:  # never raise into the control loop
            return self._fallback(t0, f"error: {exc!r}", None)

    # ------------------------------------------------------------------ internals
    def _jumped(self, z0: FloatArray, prev_z: FloatArray) -> bool:
        """z0 is further than replan_distance / replan_heading from where the previous plan has the
        car now (its states interpolated `_shift_frac` of a step on)."""
        s, f = self.settings, self._shift_frac
        x0, y0, h0 = prev_z[0].tolist()
        x1, y1, h1 = prev_z[1].tolist()
        x, y, h = z0.tolist()
        off = math.hypot(x - (x0 + f * (x1 - x0)), y - (y0 + f * (y1 - y0)))
        return off > s.replan_distance or abs(math.remainder(h - (h0 + f * (h1 - h0)), math.tau)) > s.replan_heading

    def _shifted(self) -> tuple[FloatArray, FloatArray]:
        """The previous plan one tick on (`_shift_frac` of a step); its last input held."""
        assert self._prev_states is not None and self._prev_inputs is not None
        zbar, ubar = kern.shift_plan(self._prev_states, self._prev_inputs, self.settings.dt, self._lr, self._shift_frac)
        return zbar, ubar

    def _solve(
        self, t0: float, z0: FloatArray, zd_world: FloatArray, w: float, hv: FloatArray, ud_in: FloatArray | None
    ) -> MpcResult:
        s = self.settings
        st = self.structure
        zd = zd_world.copy()
        aligned = kern.needs_alignment(zd[:, 2])
        if aligned:
            zd[:, 2] = align_heading(zd[:, 2], float(z0[2]))
        # else already unwrapped (the usual case): tick_setup shifts it by 2 pi k only
        prev_z, prev_u = self._prev_states, self._prev_inputs
        if prev_z is not None and self._jumped(z0, prev_z):
            prev_z = prev_u = None  # the guess is then a rollout of u_d from z0, as at a first tick
            self._have_dual = False
            self.replans += 1
        if prev_z is None or prev_u is None:
            prev_z, prev_u = self._no_states, self._no_inputs
        # the guess (the shifted previous plan, else a rollout of u_d), u_d, the heading normals into A
        zbar, ubar, ud, sin_cos = kern.tick_setup(
            z0, zd, not aligned, self._no_inputs if ud_in is None else ud_in, prev_z, prev_u, hv,
            s.dt, self._lr, self._u_min, self._u_max, st.a_pos_n, self._ax, self._shift_frac,
        )  # fmt: skip

        # cost: P = 2 diag(Q, R, l2) (refilled only when w changes), q = 2 Q (zbar - z_d), 2 R (ubar - u_d), l1
        new_weights = w != self._w_pushed
        if new_weights:  # fresh arrays: an earlier tick's last_problem keeps its own
            self._qd = max(w, s.weight_floor) * self._q_unit
            self._rd = max(1.0 - w, s.weight_floor) * self._r_unit
        qd, rd = self._qd, self._rd
        if new_weights:
            self._px_z[:] = 2.0 * qd
            self._px_u[:] = 2.0 * rd
            self._q2[:3] = 2.0 * qd
            self._q2[3:] = 2.0 * rd
        e_max = s.tracking_bound_min + w * (s.tracking_bound_max - s.tracking_bound_min)
        self._e_max = e_max
        u_last = self._u_last
        self._problem_args = (z0, zd, ud, qd, rd, sin_cos, e_max, hv, u_last)

        x = self._x_ws  # zero steps from the guess; _fill sets the slack
        self._relaxed = False
        if s.mode == "rti":
            x_new = self._fill_solve(x, zbar, ubar, hv, zd, ud, sin_cos, first=True, new_weights=new_weights)
            if x_new is None:
                return self._fallback(t0, self._qp_failure, z0, self._qp_iters, 1)
            qp_iters, n_sqp = self._qp_iters, 1
            sc = self._scaling
            assert sc is not None
            cost = float(self._info.obj_val) / sc.c + self._const
            max_slack = float(kern.apply_step(zbar, ubar, x_new, st.iu, st.isl))
        else:
            zbar, ubar, max_slack, cost, qp_iters, n_sqp, failure = self._sqp(
                x, zbar, ubar, hv, zd, ud, qd, rd, e_max, new_weights, sin_cos
            )
            if failure is not None:
                return self._fallback(t0, failure, z0, qp_iters, n_sqp)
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
        lo_v, lo_o, hi_v, hi_o, min_v, min_o, max_v, max_o = self._first_bounds
        v0 = min(max(v0, ul_v + lo_v, min_v), ul_v + hi_v, max_v)
        if self._caps is not None:  # the envelope's caps at the faster of its last and this speed
            lo_o, hi_o, min_o, max_o = cap_kernels.first_slip_bounds(max(ul_v, v0), ul_o, self._caps)
        o0 = min(max(o0, ul_o + lo_o, min_o), ul_o + hi_o, max_o)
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
            max_slack=max_slack,
            fallback=False,
            fallback_reason=None,
            consecutive_failures=0,
            stop_requested=False,
            caps_relaxed=self._relaxed,
        )
        return MpcResult(
            speed=v0,
            slip=o0,
            steer=math.atan(self._steer_ratio * math.tan(o0)),
            states=states,
            inputs=inputs,
            stats=stats,
        )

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
        e_max: float,
        new_weights: bool,
        sin_cos: FloatArray,
    ) -> tuple[FloatArray, FloatArray, float, float, int, int, str | None]:
        """Converged mode: damped SQP on the inputs from a rollout of the guess.

        Each QP gives a step on the inputs; it is halved until the nonlinear cost (states from a
        rollout, so the iterate stays dynamically feasible) does not increase.
        Returns (states, inputs, largest slack, cost, QP iterations, QPs, failure reason or None).
        """
        s = self.settings
        st = self.structure
        l1, l2, dt, lr = s.slack_l1, s.slack_l2, s.dt, self._lr
        z0 = zbar[0]
        # start from a rollout of the guess's inputs (dynamically feasible, its J the merit)
        ubar, zbar, merit, _ = kern.trial_step(
            z0, ubar, self._zero_steps, 0.0, hv, zd, ud, qd, rd, sin_cos, e_max, l1, l2, dt, lr
        )
        qp_iters = 0
        n_sqp = 0
        for it in range(s.sqp_max_iter):
            x_new = self._fill_solve(x, zbar, ubar, hv, zd, ud, sin_cos, first=it == 0, new_weights=new_weights)
            n_sqp += 1
            qp_iters += self._qp_iters
            if x_new is None:
                return zbar, ubar, 0.0, math.nan, qp_iters, n_sqp, self._qp_failure
            direction = x_new[st.iu : st.isl]
            sc = self._scaling
            assert sc is not None
            j_model = float(self._info.obj_val) / sc.c + self._const  # the QP's J of its step
            # halve the step (at most 10 times) until the nonlinear cost does not increase
            u_try, z_try, c_try, alpha, d_max, found = kern.line_search(
                z0, ubar, direction, merit, hv, zd, ud, qd, rd, sin_cos, e_max, l1, l2, dt, lr, 10
            )
            if not found:
                break  # no descent along the QP direction: the guess is already optimal to tolerance
            zbar, ubar, merit = z_try, u_try, c_try
            # the full step landed where the QP predicted: the linearization is exact to tolerance there
            if alpha * d_max < s.sqp_step_tol or (alpha == 1.0 and abs(merit - j_model) <= s.sqp_cost_tol * merit):
                break
        return zbar, ubar, max(float(kern.max_slack(zbar, zd, sin_cos, e_max)), 0.0), merit, qp_iters, n_sqp, None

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
            du0_min=self._du0_qp_min.copy(),
            du0_max=self._du0_qp_max.copy(),
            dt=s.dt,
            cg_to_rear=self._lr,
            u_lo=self._bound_lo[:, :2].copy(),
            u_hi=self._bound_hi[:, :2].copy(),
            du_lo=self._bound_lo[:, 2:].copy(),
            du_hi=self._bound_hi[:, 2:].copy(),
        )

    def _fallback(self, t0: float, reason: str, z0: FloatArray | None, qp_iters: int = 0, n_sqp: int = 0) -> MpcResult:
        """The shifted previous plan (or the last command held), clipped to the bounds and rates."""
        self._failures += 1
        if self._prev_states is not None and self._prev_inputs is not None:
            states, inputs = self._shifted()
            if z0 is not None:
                kern.shift_turns(states, float(z0[2]))
                states[0] = z0
        else:
            inputs = np.tile(self._u_last, (self.n_h, 1))
            states = np.tile(z0 if z0 is not None else np.zeros(3), (self.n_h + 1, 1))
        u0 = np.clip(inputs[0], self._u_last + self._du0_min, self._u_last + self._du0_max)
        u0 = np.clip(u0, self._u_min, self._u_max)
        if self._caps is not None:  # the speed caps, as on a solved tick
            ul_v, ul_o = self._u_last.tolist()
            lo_r, hi_r, lo_o, hi_o = cap_kernels.first_slip_bounds(max(ul_v, float(u0[0])), ul_o, self._caps)
            u0[1] = min(max(float(u0[1]), ul_o + lo_r, lo_o), ul_o + hi_r, hi_o)
        if not np.all(np.isfinite(u0)):
            u0 = np.zeros(2)
        inputs[0] = u0
        self._prev_states = states
        self._prev_inputs = inputs
        self._have_dual = False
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


_kernels_loaded = False  # this process has run every kernel of the tick once (see load_kernels)


def load_kernels(params: VehicleParams) -> None:
    """Compile the tick's kernels, or load them from numba's cache, before the first real tick.

    Numba compiles a kernel on its first call: ~6 s for all of them on a machine without the cache
    (a fresh checkout: the first `lvd demo` lost its first 7 s of driving to it), ~0.4 s from the
    cache. Done here, when a process makes its first Mpc, a daemon pays it while it starts (before
    systemd's READY), not in its first control tick, which would miss its deadline. Runs throwaway
    ticks in both modes, fallbacks included, so every argument type a tick passes is compiled.
    Later calls return at once.
    """
    global _kernels_loaded
    if _kernels_loaded:
        return
    _kernels_loaded = True  # first: the throwaway controllers below call this too
    cap_kernels.refresh_caps()  # runs the cap kernels too, whether or not `params` has caps
    n_h, dt, v = 8, 0.1, 1.0
    desired = np.zeros((n_h, 3))
    desired[:, 0] = v * dt * np.arange(1, n_h + 1)
    bad = desired.copy()
    bad[0, 0] = math.nan
    for mode in ("rti", "converged"):
        mpc = Mpc(params, MpcSettings(horizon_steps=n_h, dt=dt, mode=mode, deadline_s=None))
        mpc.reset((v, 0.0))
        mpc.step((0.0, 0.0, 0.0), desired, w=0.5)  # from a rollout of u_d, then OSQP's set-up
        mpc.step((0.1, 0.0, 0.0), desired, w=0.6, u_prev=(v, 0.0))  # from the shifted plan
        mpc.step((0.1, 0.0, 0.0), bad, w=0.6)  # the fallback: the shifted plan
        mpc.step((math.nan, 0.0, 0.0), desired, w=0.6)  # the fallback without a state
