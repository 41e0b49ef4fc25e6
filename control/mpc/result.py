"""What an MPC tick gives back (the input, the plan, the stats) and the nonlinear problem it solved."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


# The two per-tick records are read-only by convention, not frozen: a frozen dataclass sets each field
# through object.__setattr__, 2.2 us a tick for these two against 0.8 here (a converged tick is ~0.12 ms)
@dataclass(slots=True)
class MpcStats:
    """Per-tick statistics (read-only)."""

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
    # the speed caps bound only the applied input this tick, not the plan: its QP with them was not
    # solved within MpcSettings.caps_max_iter (False without caps in the preset, or on a fallback)
    caps_relaxed: bool = False


@dataclass(slots=True)
class MpcResult:
    """The first input to apply, the plan and the stats (read-only)."""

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
    # the bounds per step the QP had, [N, 2] each: of the inputs (u_min, u_max with the slip within
    # the speed caps at the linearization's speeds) and of their rates (step 0 against u_prev);
    # without the caps (or where the tick relaxed them) the fixed ones above, tiled
    u_lo: FloatArray
    u_hi: FloatArray
    du_lo: FloatArray
    du_hi: FloatArray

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
