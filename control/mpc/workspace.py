"""The MPC's QP in one OSQP workspace (fixed sparsity, in-place updates).

The constant data and bounds of the QP (`control.mpc.problem.QpStructure`), the fixed scaling
(`QpScaling`, OSQP's own off), the fill of the QP about a guess (`control.mpc.kernels.fill_qp`) and
the warm-started solve with RTI's iteration cap. `control.mpc.solver.Mpc` builds its ticks on it;
its docstring is the spec.
"""

from __future__ import annotations

import signal
from typing import Any

import numpy as np
import osqp
from numpy.typing import NDArray

from control.mpc import cap_kernels
from control.mpc import kernels as kern
from control.mpc.cap_kernels import cap_vector
from control.mpc.problem import QpScaling, QpStructure, build_structure, ruiz_scaling
from control.mpc.settings import MpcSettings
from vehicle.model import max_slip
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


class OsqpWorkspace:
    """The QP of an MPC tick and the OSQP solver it is pushed to (see the module docstring)."""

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
        # each tick's guess is the previous plan this far on, in steps: ticks come every period, so
        # a whole step's shift would start a 50 Hz tick's plan 80 ms ahead of the car
        self._shift_frac = min(1.0, period / s.dt)
        # the applied command moves at most one control period's rate from the last one
        self._du0_min = self._rate_min * period
        self._du0_max = self._rate_max * period
        # the plan's first input holds over a whole dt, while the commands over that interval ramp
        # a period at a time (dt / period of them); their mean is (dt + period) / 2 of rate away.
        # Bounding u_0 by one period instead left every desired path that speeds up at the car's
        # limit out of reach by the difference on every step: all rate bounds active, OSQP at
        # thousands of iterations (candidate paths at w ~ 1)
        first = 0.5 * (s.dt + period)  # s
        self._du0_qp_min = self._rate_min * first
        self._du0_qp_max = self._rate_max * first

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
        self._u_last = np.zeros(2)
        # views into the QP vectors, filled in place each tick
        self._px_z = self._px[st.iz : st.iu].reshape(n_h, 3)
        self._px_u = self._px[st.iu : st.isl].reshape(n_h, 2)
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
        # the dual of the shifted plan: every row block moves one step earlier, the last step repeats;
        # a tick under half a step (the daemon's 20 ms of a 100 ms step) keeps each row's own dual
        lead = 1 if self._shift_frac >= 0.5 else 0
        shift = []
        for r0, size in ((st.r_dyn, 3), (st.r_inp, 2), (st.r_rate, 2), (st.r_trk, 2), (st.r_slk, 1)):
            k_next = np.minimum(np.arange(n_h) + lead, n_h - 1)
            shift.append((r0 + size * k_next[:, None] + np.arange(size)).ravel())
        self._dual_shift = np.concatenate(shift)
        # the next warm start's dual: the last solution's, shifted, in OSQP's scaled rows (valid when
        # _have_dual); y_next_i = y_shift(i) E_shift(i) / E_i (set with the scaling)
        self._y_next = np.zeros(st.m)
        self._have_dual = False
        self._dual_fac = np.ones(st.m)
        self._x_start = np.zeros(st.n)  # the warm start's primal, scaled
        self._d_inv = np.ones(st.n)
        self._d = np.ones(st.n)
        one_n = np.ones(st.n)
        self._no_scaling = QpScaling(
            d=one_n, e=np.ones(st.m), c=1.0, a_fac=np.ones(self._ax.size), p_fac=one_n, q_fac=one_n
        )  # the identity: OSQP's own scaling mode, and the fill's (unused) factors before set-up
        self._cap = self._iteration_cap()  # OSQP's max_iter per solve
        # the fill kernel's maps (see mpc_kernels.fill_qp): positions in A's data of B_k's entries and
        # of A_k's varying entries (0, 2) and (1, 2), k = 1..N-1
        a_pos = st.a_pos_a.reshape(n_h - 1, 5)[:, 3:]
        self._var_pos = np.concatenate((st.a_pos_b, a_pos.ravel()))
        self._rows = np.array([st.r_dyn, st.r_inp, st.r_rate, st.r_trk, st.isl], dtype=np.intp)
        self._lin = np.array([s.dt, s.dt / self._lr])
        self._q2 = np.zeros(5)  # 2 Q and 2 R of the weights OSQP holds
        self._e_max = 0.0
        self._const = 0.0  # what the QP's objective leaves out (see fill_qp)
        # per-step bounds of the inputs and their rates (step 0's against the last applied command)
        lo_t = np.empty((n_h, 4))
        hi_t = np.empty((n_h, 4))
        lo_t[:, :2] = self._u_min
        hi_t[:, :2] = self._u_max
        lo_t[:, 2:] = self._rate_min * s.dt
        hi_t[:, 2:] = self._rate_max * s.dt
        lo_t[0, 2:] = self._du0_qp_min
        hi_t[0, 2:] = self._du0_qp_max
        self._fixed_lo = lo_t
        self._fixed_hi = hi_t
        # with the speed caps, their per-step copy (cap_kernels.cap_bounds refills the slip's columns);
        # _bound_lo/hi: the bounds of the last fill, the capped or the fixed ones
        self._cap_lo = lo_t.copy()
        self._cap_hi = hi_t.copy()
        self._bound_lo = lo_t
        self._bound_hi = hi_t
        self._capped = False  # the last fill bounded the slip by the speed caps
        self._relaxed = False  # this tick gave the caps up (see _fill_solve)
        # the safety envelope's speed caps on the steering (vehicle.steer_caps), as cap_kernels.cap_bounds
        # reads them; None where the preset has neither cap: the bounds above stay as they are
        self._caps = cap_vector(params, self._slip_max, first, s.dt, period)
        self._x_ws = np.zeros(st.n)
        self._e_inv = np.ones(st.m)
        self._e_min_inv = 1.0
        self._qp_iters = 0
        self._qp_failure = ""
        self._info: Any = None

    def _setup(self) -> osqp.OSQP:
        s = self.settings
        st = self.structure
        if s.qp_scaling == "fixed":
            self._scaling = ruiz_scaling(st, self._px, self._ax, self._q, s.qp_scaling_iterations)
        else:
            self._scaling = self._no_scaling
        self._e_inv = 1.0 / self._scaling.e
        self._e_min_inv = float(self._e_inv.max())
        self._d_inv = 1.0 / self._scaling.d
        self._d = self._scaling.d
        self._dual_fac = self._scaling.e[self._dual_shift] * self._e_inv
        self._scale()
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
            max_iter=self._cap,
            check_termination=s.osqp_check_termination,
            check_dualgap=s.osqp_check_dualgap,
            scaling=10 if s.qp_scaling == "osqp" else 0,
            rho=s.osqp_rho,
            alpha=s.osqp_alpha if s.osqp_alpha is not None else (1.6 if s.mode == "rti" else 1.4),
            adaptive_rho_interval=s.osqp_adaptive_rho_interval,
            **extra,
        )
        return solver

    def _cut_short(self, info: Any) -> bool:
        """The solve stopped at RTI's iteration cap (not at osqp_max_iter itself)."""
        return bool(info.status_val == _OSQP_MAX_ITER_REACHED and self._cap < self.settings.osqp_max_iter)

    def _iteration_cap(self) -> int:
        """OSQP's max_iter per solve: RTI's cap when set (never above osqp_max_iter), else osqp_max_iter."""
        s = self.settings
        if s.mode == "rti" and s.rti_max_iter is not None:
            return min(s.rti_max_iter, s.osqp_max_iter)
        return s.osqp_max_iter

    def _scale(self) -> None:
        """Fill the scaled copies OSQP sees from the physical QP data (at set-up; _fill does it later)."""
        sc = self._scaling
        assert sc is not None
        kern.scale_qp(
            self._ax, self._l, self._u, self._q, sc.a_fac, sc.e, sc.q_fac, self._l_fin, self._u_fin,
            self._ax_s, self._l_s, self._u_s, self._q_s,
        )  # fmt: skip
        self._scale_weights()

    def _scale_weights(self) -> None:
        """P's diagonal into OSQP's scaled copy (when w changed)."""
        sc = self._scaling
        assert sc is not None
        np.multiply(self._px, sc.p_fac, out=self._px_s)

    def _fill(
        self,
        zbar: FloatArray,
        ubar: FloatArray,
        hv: FloatArray,
        zd: FloatArray,
        ud: FloatArray,
        sin_cos: FloatArray,
        capped: bool = True,
    ) -> None:
        """Linearize about the guess (zbar_0 = z_0) and fill the cost's linear term and every bound.

        The QP's variables are the steps dz, du from the guess: A_k dz_k + B_k du_k - dz_k+1 = -d_k,
        d_k = f(zbar_k, ubar_k) + h - zbar_k+1 the guess's defect (dz_0 = 0); the input, rate and
        tracking bounds are shifted by the guess, and OSQP's scaled copies refilled (mpc_kernels.fill_qp,
        one call). With the speed caps (and `capped`), the slip's range and rate bounds per step first
        follow the guess's speeds (cap_kernels.cap_bounds): fill_qp writes every input and rate row from
        them and scales them with the fixed row scaling E (the rows' A entries are constant, so E
        still fits); without, the fixed bounds.
        """
        sc = self._scaling
        scaled = sc is not None  # before OSQP's set-up there is no scaling yet (_setup scales then)
        if sc is None:
            sc = self._no_scaling
        # a cap that binds nowhere on this guess leaves the fixed bounds: the QP of the fixed limits
        self._capped = (
            capped
            and self._caps is not None
            and cap_kernels.cap_bounds(ubar, self._u_last, self._caps, self._cap_lo, self._cap_hi)
        )
        if self._capped:
            self._bound_lo, self._bound_hi = self._cap_lo, self._cap_hi
        else:
            self._bound_lo, self._bound_hi = self._fixed_lo, self._fixed_hi
        self._const = kern.fill_qp(
            zbar, ubar, hv, zd, ud, sin_cos, self._u_last, self._e_max, self._q2, self._lin, self._var_pos,
            self._rows, self._bound_lo, self._bound_hi, self._ax, self._l, self._u, self._q, self._x_ws,
            scaled, sc.a_fac, sc.e, sc.q_fac, self._l_fin, self._u_fin, self._ax_s, self._l_s, self._u_s, self._q_s,
            self._d_inv, self._x_start,
        )  # fmt: skip

    def _fill_solve(
        self,
        x: FloatArray,
        zbar: FloatArray,
        ubar: FloatArray,
        hv: FloatArray,
        zd: FloatArray,
        ud: FloatArray,
        sin_cos: FloatArray,
        first: bool,
        new_weights: bool,
    ) -> FloatArray | None:
        """Fill the QP about the guess and solve it (_fill, _qp); None on failure.

        With the speed caps: when their QP is not solved within `caps_max_iter` (a curve the car
        cannot take at the speed, see MpcSettings), the tick gives them up (`_relaxed`, for the
        rest of a converged tick's QPs too) and solves the QP of the fixed limits from the same
        warm start; the applied input is capped all the same (the solver projects it)."""
        self._fill(zbar, ubar, hv, zd, ud, sin_cos, not self._relaxed)
        x_new = self._qp(x, first, new_weights)
        if x_new is None and self._capped:
            self._relaxed = True
            iters = self._qp_iters
            self._fill(zbar, ubar, hv, zd, ud, sin_cos, False)
            x_new = self._qp(x, first, new_weights)
            self._qp_iters += iters
        return x_new

    def _qp(self, x: FloatArray, first: bool, new_weights: bool) -> FloatArray | None:
        """Push the filled QP to OSQP, solve it from x (and the shifted dual), return its solution.

        None on failure (the reason in self._qp_failure). Iterations in self._qp_iters, info in self._info.
        """
        s = self.settings
        if self._solver is None:
            self._solver = self._setup()
            # the fill ran before the scaling existed: the warm start's scaled copy is made here once
            np.multiply(x, self._d_inv, out=self._x_start)
        else:
            # q moves with the guess in every QP (steps from it); P only with w. _fill scaled the rest.
            push_p = first and new_weights
            if push_p:
                self._scale_weights()
            ext = self._solver._solver
            ext.update_data_vec(q=self._q_s, l=self._l_s, u=self._u_s)
            ext.update_data_mat(P_x=self._px_s if push_p else None, P_i=None, A_x=self._ax_s, A_i=None)
        ext = self._solver._solver
        if first and s.warm_start_dual and self._have_dual:
            ext.warm_start(self._x_start, self._y_next)
        else:
            ext.warm_start(self._x_start, None)
        cap = self._cap
        # the QP with the speed caps has its own budget (caps_max_iter); past it _fill_solve relaxes them
        limit = min(s.caps_max_iter, s.osqp_max_iter) if self._capped else s.osqp_max_iter
        if limit < cap:
            self._solver.update_settings(max_iter=limit)
        ext.solve()
        if limit < cap:
            self._solver.update_settings(max_iter=cap)
        info = ext.info
        iters = int(info.iter)
        cut_short = self._cut_short(info)
        if cut_short and limit > cap and float(info.prim_res) * self._e_min_inv > s.rti_max_residual:
            # RTI's cap cut a solve that is still far from feasible (a jump of the reference, a start
            # far off the path): go on from its iterate (OSQP warm-starts from it) to the limit
            self._solver.update_settings(max_iter=limit - cap)
            ext.solve()
            self._solver.update_settings(max_iter=cap)
            info = ext.info
            iters += int(info.iter)
            cut_short = self._cut_short(info)
        self._info = info
        self._qp_iters = iters
        status_val = info.status_val
        if status_val == _OSQP_SIGINT:
            signal.raise_signal(signal.SIGINT)
        solved = status_val in (_OSQP_SOLVED, _OSQP_SOLVED_INACCURATE)
        if not solved and not (cut_short and float(info.prim_res) * self._e_min_inv <= s.rti_max_residual):
            self._qp_failure = f"osqp status {info.status}"
            return None
        sol = ext.solution
        # physical units, and the next warm start's shifted dual
        x_new, finite = kern.take_solution(
            sol.x, sol.y, self._d, self._dual_shift, self._dual_fac, self._y_next, s.warm_start_dual
        )
        if not finite:
            self._qp_failure = "non-finite solution"
            return None
        self._have_dual = s.warm_start_dual
        out: FloatArray = x_new
        return out
