"""The MPC's speed caps on the steering, compiled: the safety envelope's lateral-acceleration and
jerk caps (`vehicle.steer_caps`, one formula for the bridge and the MPC) as the per-step slip and
slip-rate bounds of the QP (`cap_bounds`, every linearization) and of the applied input
(`first_slip_bounds`), from a vehicle's numbers packed by `cap_vector`. The QP's other kernels:
`control.mpc.kernels`."""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from vehicle import steer_caps
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]

# The envelope's speed caps, the same Python functions compiled (vehicle.steer_caps: one formula
# for the bridge and the MPC). Numba's cache of a kernel calling them does not notice an edit of
# steer_caps.py: `caps_stale` checks the compiled copies against it (control.mpc.solver.load_kernels)
angle_cap = njit(cache=True, nogil=True)(steer_caps.angle_cap)
rate_cap = njit(cache=True, nogil=True)(steer_caps.rate_cap)

# caps [9] of slip_caps, cap_bounds and first_slip_bounds: the vehicle's numbers, then the times
CAP_LOCK = 0  # max_steer, rad
CAP_RATE = 1  # max_steer_rate, rad/s
CAP_WHEELBASE = 2  # L, m
CAP_LR = 3  # l_r, m
CAP_ACCEL = 4  # max_lateral_accel, m/s^2 (inf: none)
CAP_JERK = 5  # max_lateral_jerk, m/s^3 (inf: none)
CAP_SLIP_MAX = 6  # the slip angle at the lock (vehicle.model.max_slip), rad
CAP_FIRST = 7  # the QP's first rate row spans this much of rate (the command ramp's mean), s
CAP_DT = 8  # the prediction step, s
CAP_PERIOD = 9  # the applied command's rate span (the control period), s
CAP_SIZE = 10


def cap_vector(params: VehicleParams, slip_max: float, first: float, dt: float, period: float) -> FloatArray | None:
    """The caps [CAP_SIZE] of `params` as the kernels read them, with the times of the QP's first
    rate row (s), the prediction step (s) and the control period (s); None where the preset has
    neither cap (the fixed bounds then hold)."""
    if params.max_lateral_accel is None and params.max_lateral_jerk is None:
        return None
    accel, jerk = steer_caps.lateral_limits(params)
    caps = np.empty(CAP_SIZE)
    caps[CAP_LOCK] = params.max_steer
    caps[CAP_RATE] = params.max_steer_rate
    caps[CAP_WHEELBASE] = params.wheelbase
    caps[CAP_LR] = params.cg_to_rear
    caps[CAP_ACCEL] = accel
    caps[CAP_JERK] = jerk
    caps[CAP_SLIP_MAX] = slip_max
    caps[CAP_FIRST] = first
    caps[CAP_DT] = dt
    caps[CAP_PERIOD] = period
    return caps


@njit(cache=True, nogil=True)
def slip_caps(speed: float, caps: FloatArray) -> tuple[float, float]:
    """(slip angle cap rad, slip rate cap rad/s) at `speed` (m/s): the envelope's front-wheel caps
    (angle_cap, rate_cap) in the input's slip. The angle maps exactly (omega = atan(l_r / L tan
    delta), monotone); the rate by l_r / L, the least d(omega)/d(delta) over the steering range, as
    the fixed rate bound does. Uncapped: exactly the fixed bounds (the slip lock, max_steer_rate l_r / L)."""
    lock = caps[CAP_LOCK]
    wb = caps[CAP_WHEELBASE]
    lr = caps[CAP_LR]
    steer = angle_cap(speed, lock, wb, caps[CAP_ACCEL])
    slip = caps[CAP_SLIP_MAX] if steer >= lock else math.atan(lr / wb * math.tan(steer))
    slip_rate = rate_cap(speed, caps[CAP_RATE], wb, caps[CAP_JERK]) * lr / wb
    return slip, slip_rate


@njit(cache=True, nogil=True)
def cap_bounds(
    ubar: FloatArray, u_last: FloatArray, caps: FloatArray, bound_lo: FloatArray, bound_hi: FloatArray
) -> bool:
    """The per-step slip bounds of the QP from the speed caps (in place: bound_lo/hi [N, 4] columns
    1, the slip range, and 3, the slip rate per step; fill_qp takes them from there).

    Step k's caps are those at the faster end of the step along the linearization (the envelope's
    rule for a tick: the larger of the last and this output's speed): max(ubar_k-1, ubar_k), with
    u_last's speed before step 0, so a plan that speeds up is held to the cap of its higher speed.
    Step 0's rate spans `CAP_FIRST` s, the others `CAP_DT`.

    A slip already beyond the cap (the speed rose, an engage picked the steering up there) must not
    make the QP infeasible: the range is widened to what a return at the rate limit from u_last
    reaches, hi_k = max(cap_k, hi_k-1 - rate_k dt_k) from hi_-1 = u_last's slip (lo_k likewise), so
    the plan moves back towards the cap at the full rate, as the envelope would, and the greedy
    projection of the previous step onto each range is always within the step's rate (the range
    never shrinks by more than the rate in one step). Within the cap the range is +-cap; never
    beyond the lock. Returns whether a cap binds: some bound is tighter than the fixed limits.
    """
    n = ubar.shape[0]
    slip_max = caps[CAP_SLIP_MAX]
    hi_prev = u_last[1]
    lo_prev = u_last[1]
    v_prev = u_last[0]
    rate_free = caps[CAP_RATE] * caps[CAP_LR] / caps[CAP_WHEELBASE]  # rad/s, the fixed slip rate
    tighter = False
    for k in range(n):
        v = ubar[k, 0]
        slip, slip_rate = slip_caps(max(v_prev, v), caps)
        v_prev = v
        tighter = tighter or slip < slip_max or slip_rate < rate_free
        step = slip_rate * (caps[CAP_FIRST] if k == 0 else caps[CAP_DT])  # rad
        hi = min(slip_max, max(slip, hi_prev - step))
        lo = max(-slip_max, min(-slip, lo_prev + step))
        bound_lo[k, 1] = lo
        bound_hi[k, 1] = hi
        bound_lo[k, 3] = -step
        bound_hi[k, 3] = step
        hi_prev = hi
        lo_prev = lo
    return tighter


@njit(cache=True, nogil=True)
def first_slip_bounds(speed: float, slip_last: float, caps: FloatArray) -> tuple[float, float, float, float]:
    """The applied slip's bounds at `speed` (m/s, the larger of the last and this command's):
    (rate down, rate up) over one control period against `slip_last` (rad), and (low, high) of
    the range, the cap widened to a return at that rate (as in cap_bounds)."""
    slip, slip_rate = slip_caps(speed, caps)
    step = slip_rate * caps[CAP_PERIOD]
    slip_max = caps[CAP_SLIP_MAX]
    hi = min(slip_max, max(slip, slip_last - step))
    lo = max(-slip_max, min(-slip, slip_last + step))
    return -step, step, lo, hi


def caps_stale() -> bool:
    """Whether the compiled cap kernels disagree with vehicle.steer_caps (plain Python) on a probe:
    numba's cache of cap_bounds and first_slip_bounds predates an edit of steer_caps.py."""
    lock, rate, wb, lr, accel, jerk = 0.5, 0.5, 2.8, 1.7, 6.0, 40.0  # rad, rad/s, m, m, m/s^2, m/s^3
    slip_max = math.atan(lr / wb * math.tan(lock))
    caps = np.array([lock, rate, wb, lr, accel, jerk, slip_max, 0.1, 0.1, 0.1])  # the times 0.1 s
    lo = np.zeros((1, 4))
    hi = np.zeros((1, 4))
    for v in (0.0, 0.05, 2.0, 8.0, 20.0, 30.0):  # m/s: under CAP_MIN_SPEED, uncapped, each cap binding
        steer = steer_caps.angle_cap(v, lock, wb, accel)
        slip = slip_max if steer >= lock else math.atan(lr / wb * math.tan(steer))
        step = steer_caps.rate_cap(v, rate, wb, jerk) * lr / wb * 0.1
        cap_bounds(np.array([[v, 0.0]]), np.array([v, 0.0]), caps, lo, hi)
        if (hi[0, 1], hi[0, 3]) != (slip, step) or first_slip_bounds(v, 0.0, caps) != (-step, step, -slip, slip):
            return True
    return False


def refresh_caps() -> None:
    """Recompile the cap kernels when their cache is stale (caps_stale): the callee first."""
    if caps_stale():
        for kernel in (slip_caps, cap_bounds, first_slip_bounds):
            kernel.recompile()
