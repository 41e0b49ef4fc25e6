"""The paper's constrained NMPC as a sequentially linearized MPC solved by OSQP.

Problem (per tick, horizon N steps of dt):

    min  sum_k (z_d,k - z_k)^T Q (z_d,k - z_k) + (u_k - u_d,k)^T R (u_k - u_d,k) + l1 s_k + l2 s_k^2
    s.t. z_0 = current state
         z_k+1 = f(z_k, u_k) + h                  (nominal kinematic model, vision correction h)
         0 <= v_k <= max_speed, |omega_k| <= max_slip
         rate bounds on u_k - u_k-1 (k = 0 against the last applied command)
         |n_k . (p_k - p_d,k)| <= e_max + s_k, s_k >= 0   (soft cross-track bound)

f is linearized about a guess trajectory (z_k+1 = A_k z_k + B_k u_k + c_k) and the QP is solved
by OSQP. RTI mode (default) solves one QP per tick about the previous solution shifted by one
step. Converged mode re-linearizes (SQP) until the input step is below `sqp_step_tol`: each QP gives
a direction on the inputs, the step is halved until the nonlinear cost (states from a rollout, so the
iterate stays dynamically feasible) does not increase; without such globalization the full-step SQP
oscillated on passenger-car instances. The positions in the QP are relative to the vehicle (the
model is translation invariant), which keeps the numbers small.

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
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import osqp
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from control.mpc_problem import QpStructure, build_structure
from control.reference import align_heading
from vehicle.model import max_slip, slip_to_steer
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]

_INF = 1e30
_OSQP_SOLVED = 1  # osqp.SolverStatus.OSQP_SOLVED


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
    osqp_eps_abs: float = Field(default=1e-5, gt=0)
    osqp_eps_rel: float = Field(default=1e-5, gt=0)
    osqp_polishing: bool = False
    osqp_check_termination: int = Field(
        default=5, ge=1, description="OSQP checks convergence every this many iterations"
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
        self._ax_n = np.empty((n_h, 2, 2))

    # ------------------------------------------------------------------ public

    def reset(self, u_prev: ArrayLike = (0.0, 0.0)) -> None:
        """Forget the previous plan and set the last applied command."""
        self._prev_states = None
        self._prev_inputs = None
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
            z0 = np.asarray(state, dtype=float).reshape(3)
            zd = np.asarray(desired, dtype=float)
            if zd.shape != (self.n_h, 3):
                return self._fallback(t0, f"desired trajectory has shape {zd.shape}, want {(self.n_h, 3)}", None)
            hv = np.zeros(3) if h is None else np.asarray(h, dtype=float).reshape(3)
            wf = float(w)
            ud_in = None if u_desired is None else np.asarray(u_desired, dtype=float).reshape(self.n_h, 2)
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
        ud[1:, 1] = np.arcsin(np.clip(ratio, -1.0, 1.0))
        ud[0] = ud[1]
        np.clip(ud, self._u_min, self._u_max, out=ud)
        return ud

    def _setup(self) -> osqp.OSQP:
        s = self.settings
        st = self.structure
        solver = osqp.OSQP()
        extra = {"time_limit": s.deadline_s} if s.deadline_s else {}
        solver.setup(
            st.p_matrix(self._px),
            self._q,
            st.a_matrix(self._ax),
            self._l,
            self._u,
            verbose=False,
            warm_starting=True,
            polishing=s.osqp_polishing,
            eps_abs=s.osqp_eps_abs,
            eps_rel=s.osqp_eps_rel,
            max_iter=s.osqp_max_iter,
            check_termination=s.osqp_check_termination,
            **extra,
        )
        return solver

    def _linearize(self, zbar: FloatArray, ubar: FloatArray, hv: FloatArray) -> None:
        """Fill the dynamics entries of A and the dynamics bounds from the guess (zbar_0 = z_0)."""
        st = self.structure
        dt, lr = self.settings.dt, self._lr
        v = ubar[:, 0]
        om = ubar[:, 1]
        rho = zbar[:-1, 2]
        course = rho + om
        cc, sc = np.cos(course), np.sin(course)
        so, co = np.sin(om), np.cos(om)
        dvs = dt * v * sc
        dvc = dt * v * cc
        # A_k, k = 1..N-1: entries (0,0),(1,1),(2,2),(0,2),(1,2)
        a = self._ax
        n1 = self.n_h - 1
        av = np.empty((n1, 5))
        av[:, :3] = 1.0
        av[:, 3] = -dvs[1:]
        av[:, 4] = dvc[1:]
        a[st.a_pos_a] = av.ravel()
        bv = np.empty((self.n_h, 6))
        bv[:, 0] = dt * cc
        bv[:, 1] = -dvs
        bv[:, 2] = dt * sc
        bv[:, 3] = dvc
        bv[:, 4] = dt * so / lr
        bv[:, 5] = dt * v * co / lr
        a[st.a_pos_b] = bv.ravel()
        # c_k = f(zbar, ubar) + h - A zbar - B ubar, in closed form
        c = np.empty((self.n_h, 3))
        c[:, 0] = hv[0] + dvs * course
        c[:, 1] = hv[1] - dvc * course
        c[:, 2] = hv[2] - bv[:, 5] * om
        # k = 0: A_0 z_0 moves to the bounds
        z0 = zbar[0]
        c[0, 0] += z0[0] - dvs[0] * z0[2]
        c[0, 1] += z0[1] + dvc[0] * z0[2]
        c[0, 2] += z0[2]
        rhs = -c.ravel()
        self._l[st.r_dyn : st.r_inp] = rhs
        self._u[st.r_dyn : st.r_inp] = rhs

    def _guess(self, z0: FloatArray, ud: FloatArray, hv: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The linearization trajectory (world frame): the shifted previous plan, else a rollout of u_d."""
        if self._prev_states is not None and self._prev_inputs is not None:
            zbar, ubar = self._shifted()
            zbar[:, 2] += 2.0 * math.pi * round((z0[2] - zbar[0, 2]) / (2.0 * math.pi))
            zbar[0] = z0
            return zbar, ubar
        ubar = ud.copy()
        zbar = np.empty((self.n_h + 1, 3))
        zbar[0] = z0
        dt, lr = self.settings.dt, self._lr
        for k in range(self.n_h):
            v, om = ubar[k]
            course = zbar[k, 2] + om
            zbar[k + 1] = zbar[k] + dt * np.array([v * math.cos(course), v * math.sin(course), v * math.sin(om) / lr])
            zbar[k + 1] += hv
        return zbar, ubar

    def _shifted(self) -> tuple[FloatArray, FloatArray]:
        assert self._prev_states is not None and self._prev_inputs is not None
        zp, up = self._prev_states, self._prev_inputs
        dt, lr = self.settings.dt, self._lr
        ubar = np.empty_like(up)
        ubar[:-1] = up[1:]
        ubar[-1] = up[-1]
        zbar = np.empty_like(zp)
        zbar[:-1] = zp[1:]
        v, om = up[-1]
        course = zp[-1, 2] + om
        zbar[-1] = zp[-1] + dt * np.array([v * math.cos(course), v * math.sin(course), v * math.sin(om) / lr])
        return zbar, ubar

    def _solve(
        self, t0: float, z0: FloatArray, zd_world: FloatArray, w: float, hv: FloatArray, ud_in: FloatArray | None
    ) -> MpcResult:
        s = self.settings
        st = self.structure
        n_h = self.n_h
        zd = zd_world.copy()
        zd[:, 2] = align_heading(zd[:, 2], float(z0[2]))
        ud = self._feed_forward(zd) if ud_in is None else ud_in
        zbar, ubar = self._guess(z0, ud, hv)
        ox, oy = float(z0[0]), float(z0[1])
        zbar[:, 0] -= ox
        zbar[:, 1] -= oy
        zd_rel = zd.copy()
        zd_rel[:, 0] -= ox
        zd_rel[:, 1] -= oy

        # cost: P = 2 diag(Q, R, l2), q = -2 Q z_d, -2 R u_d, l1
        qd = max(w, s.weight_floor) * self._q_unit
        rd = max(1.0 - w, s.weight_floor) * self._r_unit
        self._px_z[:] = 2.0 * qd
        self._px_u[:] = 2.0 * rd
        np.multiply(zd_rel, -2.0 * qd, out=self._q_z)
        np.multiply(ud, -2.0 * rd, out=self._q_u)
        # tracking bounds: normal of the desired path at each point
        nrm = np.empty((n_h, 2))
        np.sin(zd[:, 2], out=nrm[:, 0])
        nrm[:, 0] *= -1.0
        np.cos(zd[:, 2], out=nrm[:, 1])
        self._ax_n[:] = nrm[:, None, :]
        self._ax[st.a_pos_n] = self._ax_n.ravel()
        e_max = s.tracking_bound_min + w * (s.tracking_bound_max - s.tracking_bound_min)
        npd = nrm[:, 0] * zd_rel[:, 0] + nrm[:, 1] * zd_rel[:, 1]
        np.add(npd, e_max, out=self._u_trk)
        np.subtract(npd, e_max, out=self._l_trk)
        # first-step rate bound against the last applied command
        u_last = self._u_last
        self._l[st.r_rate : st.r_rate + 2] = u_last + self._du0_min
        self._u[st.r_rate : st.r_rate + 2] = u_last + self._du0_max
        self._problem_args = (z0.copy(), zd, ud.copy(), qd, rd, nrm, e_max, hv.copy(), u_last.copy())

        max_it = 1 if s.mode == "rti" else s.sqp_max_iter
        if max_it > 1:
            zbar = self._rollout(zbar[0], ubar, hv)
            merit = self._merit(zbar, ubar, zd_rel, ud, qd, rd, nrm, e_max)
        qp_iters = 0
        x: FloatArray = np.concatenate((zbar[1:].ravel(), ubar.ravel(), np.zeros(n_h)))
        status = "unsolved"
        prim_res = math.nan
        n_sqp = 0
        for it in range(max_it):
            self._linearize(zbar, ubar, hv)
            if self._solver is None:
                self._solver = self._setup()
                ext = self._solver._solver
            else:
                ext = self._solver._solver
                if it == 0:
                    ext.update_data_vec(q=self._q, l=self._l, u=self._u)
                    ext.update_data_mat(P_x=self._px, P_i=None, A_x=self._ax, A_i=None)
                else:
                    ext.update_data_vec(q=None, l=self._l, u=self._u)
                    ext.update_data_mat(P_x=None, P_i=None, A_x=self._ax, A_i=None)
            ext.warm_start(x, None)
            ext.solve()
            info = ext.info
            n_sqp += 1
            qp_iters += int(info.iter)
            status_val = info.status_val
            sol_x = ext.solution.x
            x_new = np.array(sol_x)
            if status_val != _OSQP_SOLVED or not math.isfinite(float(x_new.sum())):
                status = str(info.status)
                reason = f"osqp status {status}" if status_val != _OSQP_SOLVED else "non-finite solution"
                return self._fallback(t0, reason, z0, qp_iters, n_sqp)
            z_new = x_new[st.iz : st.iu].reshape(n_h, 3)
            u_new = x_new[st.iu : st.isl].reshape(n_h, 2)
            if max_it == 1:
                zbar[1:] = z_new
                ubar = u_new
                x = x_new
                break
            # converged mode: a damped step on the inputs, accepted when the nonlinear cost (states
            # from a rollout, so the iterate stays dynamically feasible) does not increase
            direction = u_new - ubar
            alpha = 1.0
            for _ in range(10):
                u_try = ubar + alpha * direction
                z_try = self._rollout(zbar[0], u_try, hv)
                c_try = self._merit(z_try, u_try, zd_rel, ud, qd, rd, nrm, e_max)
                if c_try <= merit + 1e-12 * abs(merit):
                    break
                alpha *= 0.5
            else:
                break  # no descent along the QP direction: the guess is already optimal to tolerance
            step_size = alpha * float(np.abs(direction).max())
            zbar, ubar, merit = z_try, u_try, c_try
            e = np.abs(nrm[:, 0] * (zbar[1:, 0] - zd_rel[:, 0]) + nrm[:, 1] * (zbar[1:, 1] - zd_rel[:, 1]))
            x = np.concatenate((zbar[1:].ravel(), ubar.ravel(), np.maximum(e - e_max, 0.0)))
            if step_size < s.sqp_step_tol:
                break
        status = str(info.status)
        prim_res = float(info.prim_res)

        elapsed = time.perf_counter() - t0
        if s.deadline_s is not None and elapsed > s.deadline_s:
            return self._fallback(
                t0, f"deadline: {elapsed * 1e3:.3f} ms > {s.deadline_s * 1e3:.3f} ms", z0, qp_iters, n_sqp
            )

        slack = x[st.isl :]
        dz = zbar[1:] - zd_rel
        du = ubar - ud
        cost = float(
            (dz * dz * qd).sum() + (du * du * rd).sum() + s.slack_l1 * slack.sum() + s.slack_l2 * (slack * slack).sum()
        )
        zbar[:, 0] += ox
        zbar[:, 1] += oy
        states = zbar
        inputs = ubar.copy()
        # OSQP meets the bounds to its tolerance: project the applied input exactly onto them
        u0 = np.minimum(np.maximum(inputs[0], u_last + self._du0_min), u_last + self._du0_max)
        u0 = np.minimum(np.maximum(u0, self._u_min), self._u_max)
        inputs[0] = u0
        self._prev_states = states
        self._prev_inputs = inputs
        self._u_last = u0.copy()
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
        slip = float(u0[1])
        return MpcResult(
            speed=float(u0[0]),
            slip=slip,
            steer=math.atan(self._steer_ratio * math.tan(slip)),
            states=states,
            inputs=inputs,
            stats=stats,
        )

    def _rollout(self, z0: FloatArray, u: FloatArray, hv: FloatArray) -> FloatArray:
        """z_0 .. z_N of the nominal model plus h (a scalar loop: used in converged mode only)."""
        dt, lr = self.settings.dt, self._lr
        hx, hy, hr = (float(c) for c in hv)
        out = np.empty((u.shape[0] + 1, 3))
        x, y, rho = (float(c) for c in z0)
        out[0] = x, y, rho
        for k, (v, om) in enumerate(u.tolist()):
            course = rho + om
            x += dt * v * math.cos(course) + hx
            y += dt * v * math.sin(course) + hy
            rho += dt * v * math.sin(om) / lr + hr
            out[k + 1] = x, y, rho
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
        z0, zd, ud, qd, rd, nrm, e_max, hv, u_prev = self._problem_args
        s = self.settings
        return ProblemData(
            z0=z0,
            z_desired=zd,
            u_desired=ud,
            q_diag=qd,
            r_diag=rd,
            normals=nrm,
            e_max=e_max,
            slack_l1=s.slack_l1,
            slack_l2=s.slack_l2,
            h=hv,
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
