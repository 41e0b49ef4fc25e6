"""An independent nonlinear solve of the MPC problem with CasADi + IPOPT (reference for tests and bench).

CasADi is a development dependency: `IpoptReference` imports it on construction and raises
ImportError where it is missing. The problem is `control.mpc.result.ProblemData`: the same cost,
nominal dynamics (+ h), input, rate and soft cross-track bounds, but solved without linearization.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.mpc.result import ProblemData

FloatArray = NDArray[np.float64]


def casadi_available() -> str | None:
    """None where casadi imports, else the reason it does not."""
    try:
        importlib.import_module("casadi")
    except ImportError as exc:
        return f"casadi is not installed ({exc}); `pip install casadi` to run the IPOPT reference"
    return None


@dataclass(frozen=True)
class NlpSolution:
    states: FloatArray  # [N + 1, 3]
    inputs: FloatArray  # [N, 2]
    slack: FloatArray  # [N]
    cost: float
    solve_time_s: float
    status: str
    success: bool


class IpoptReference:
    """The MPC's nonlinear program for horizon N and step dt, built once, solved by IPOPT."""

    def __init__(self, horizon: int, dt: float, cg_to_rear: float, tol: float = 1e-10) -> None:
        ca: Any = importlib.import_module("casadi")
        self._ca = ca
        self.n_h = horizon
        n_h = horizon
        z = ca.SX.sym("z", 3, n_h)  # z_1 .. z_N
        u = ca.SX.sym("u", 2, n_h)
        sl = ca.SX.sym("s", 1, n_h)
        # parameters
        z0 = ca.SX.sym("z0", 3)
        zd = ca.SX.sym("zd", 3, n_h)
        ud = ca.SX.sym("ud", 2, n_h)
        nrm = ca.SX.sym("n", 2, n_h)
        qd = ca.SX.sym("qd", 3)
        rd = ca.SX.sym("rd", 2)
        h = ca.SX.sym("h", 3)
        u_prev = ca.SX.sym("up", 2)
        e_max = ca.SX.sym("emax")
        l1 = ca.SX.sym("l1")
        l2 = ca.SX.sym("l2")

        cost = 0
        g_dyn = []
        g_rate = []
        g_trk = []
        zk = z0
        for k in range(n_h):
            v, om = u[0, k], u[1, k]
            course = zk[2] + om
            f = zk + dt * ca.vertcat(v * ca.cos(course), v * ca.sin(course), v * ca.sin(om) / cg_to_rear) + h
            g_dyn.append(z[:, k] - f)
            zk = z[:, k]
            dz = zd[:, k] - zk
            du = u[:, k] - ud[:, k]
            cost += ca.sum1(qd * dz**2) + ca.sum1(rd * du**2) + l1 * sl[0, k] + l2 * sl[0, k] ** 2
            prev = u_prev if k == 0 else u[:, k - 1]
            g_rate.append(u[:, k] - prev)
            e = nrm[0, k] * (zk[0] - zd[0, k]) + nrm[1, k] * (zk[1] - zd[1, k])
            g_trk.append(ca.vertcat(e - sl[0, k], e + sl[0, k]))
        x = ca.vertcat(ca.vec(z), ca.vec(u), ca.vec(sl))
        p = ca.vertcat(z0, ca.vec(zd), ca.vec(ud), ca.vec(nrm), qd, rd, h, u_prev, e_max, l1, l2)
        g = ca.vertcat(*g_dyn, *g_rate, *g_trk)
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.acceptable_tol": tol,
            "ipopt.max_iter": 500,
            "ipopt.bound_relax_factor": 0.0,
        }
        self._solver = ca.nlpsol("mpc_ref", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, opts)
        self._warm_opts = dict(opts)
        self._warm_opts.update(
            {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-9,
                "ipopt.warm_start_mult_bound_push": 1e-9,
                "ipopt.mu_init": 1e-6,
            }
        )
        self._solver_warm = ca.nlpsol("mpc_ref_warm", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, self._warm_opts)
        self._lam_x: Any = None
        self._lam_g: Any = None
        self._x_prev: FloatArray | None = None

    def solve(
        self, pd: ProblemData, guess: tuple[FloatArray, FloatArray] | None = None, warm: bool = False
    ) -> NlpSolution:
        """Solve `pd`. guess = (states [N + 1, 3], inputs [N, 2]) as initial point (default: zeros);
        warm=True also reuses the multipliers of the previous solve (IPOPT warm start)."""
        n_h = self.n_h
        p = np.concatenate(
            (
                pd.z0,
                pd.z_desired.ravel(),
                pd.u_desired.ravel(),
                pd.normals.ravel(),
                pd.q_diag,
                pd.r_diag,
                pd.h,
                pd.u_prev,
                [pd.e_max, pd.slack_l1, pd.slack_l2],
            )
        )
        inf = np.inf
        # the per-step bounds: the speed caps move the slip's with the speed (ProblemData.u_lo ..)
        lbx = np.concatenate((np.full(3 * n_h, -inf), pd.u_lo.ravel(), np.zeros(n_h)))
        ubx = np.concatenate((np.full(3 * n_h, inf), pd.u_hi.ravel(), np.full(n_h, inf)))
        lbg = np.concatenate((np.zeros(3 * n_h), pd.du_lo.ravel(), np.tile([-inf, -pd.e_max], n_h)))
        ubg = np.concatenate((np.zeros(3 * n_h), pd.du_hi.ravel(), np.tile([pd.e_max, inf], n_h)))
        if guess is not None:
            zs, us = guess
            x0 = np.concatenate((np.asarray(zs)[1:].ravel(), np.asarray(us).ravel(), np.zeros(n_h)))
        else:
            x0 = np.zeros(6 * n_h)
        args: dict[str, Any] = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        solver = self._solver
        if warm and self._lam_x is not None:
            args["lam_x0"] = self._lam_x
            args["lam_g0"] = self._lam_g
            solver = self._solver_warm
        t0 = time.perf_counter()
        res = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        self._lam_x = res["lam_x"]
        self._lam_g = res["lam_g"]
        x = np.asarray(res["x"]).ravel()
        zs = np.concatenate((pd.z0[None, :], x[: 3 * n_h].reshape(n_h, 3)), axis=0)
        us = x[3 * n_h : 5 * n_h].reshape(n_h, 2)
        return NlpSolution(
            states=zs,
            inputs=us,
            slack=x[5 * n_h :],
            cost=float(res["f"]),
            solve_time_s=elapsed,
            status=str(stats.get("return_status", "")),
            success=bool(stats.get("success", False)),
        )
