"""Compiled (numba) kernels of the MPC tick: the QP fill, the rollout, the cost and the feed-forward.

A tick of `control.mpc.solver.Mpc` used to be some hundred fused numpy calls on arrays of N = 30; each
costs ~1-3 us here whatever its size, so they took about twice OSQP's own solve. Each kernel here
does one of those jobs in one call (~1 us), with the same arithmetic as the numpy code it replaced
(up to the order of additions in the rollout's sums, which is now the sequential one of
`vehicle.model.step`).

Compiled on first use (~5 s for all of them) and cached next to this file (`cache=True`: later
processes load the machine code in ~0.4 s); `control.mpc.solver.load_kernels` does it when a process makes
its first Mpc, so no control tick pays it. Plain loops over the horizon: they run as machine code,
not Python. The code is compiled for the generic x86-64 (or other architecture's) CPU unless
NUMBA_CPU_NAME says otherwise, so the cache is portable: the vcan VM (another CPU model, emulated)
and any other machine sharing the checkout load it instead of compiling again (these scalar loops
run as fast as the host-tuned build: bench/mpc.py's converged tick 102-105 us either way).
"""

from __future__ import annotations

import math
import os

# before numba is imported: it reads its configuration once, then
os.environ.setdefault("NUMBA_CPU_NAME", "generic")

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


@njit(cache=True, nogil=True)
def all_finite(a: FloatArray) -> bool:
    """Every element of a (any shape) is finite."""
    for x in a.flat:  # noqa: SIM110 (a plain loop: numba compiles it, and stops at the first)
        if not math.isfinite(x):
            return False
    return True


@njit(cache=True, nogil=True)
def cross_track(ex: float, ey: float, sin_cos: FloatArray, k: int) -> float:
    """n . (p - p_d) at step k, n = (-sin, cos) of the desired heading; (ex, ey) = p - p_d."""
    e: float = sin_cos[1, k] * ey - sin_cos[0, k] * ex
    return e


@njit(cache=True, nogil=True)
def shift_turns(a: FloatArray, heading: float) -> None:
    """Move the headings a[:, 2] by the whole turns between `heading` and a[0, 2] (in place)."""
    turns = round((heading - a[0, 2]) / (2.0 * math.pi))
    if turns != 0:
        for k in range(a.shape[0]):
            a[k, 2] += 2.0 * math.pi * turns


@njit(cache=True, nogil=True)
def needs_alignment(head: FloatArray) -> bool:
    """The headings span more than pi and jump by more than pi somewhere (wrapped, not unwrapped)."""
    lo = head[0]
    hi = head[0]
    jump = 0.0
    for k in range(1, head.size):
        lo = min(lo, head[k])
        hi = max(hi, head[k])
        jump = max(jump, abs(head[k] - head[k - 1]))
    return hi - lo > math.pi and jump > math.pi


@njit(cache=True, nogil=True)
def feed_forward(zd: FloatArray, dt: float, lr: float, u_min: FloatArray, u_max: FloatArray) -> FloatArray:
    """u_d [N, 2] from the desired states [N, 3]: speed from the spacing, slip from the heading change."""
    n = zd.shape[0]
    ud = np.empty((n, 2))
    for k in range(1, n):
        dx = zd[k, 0] - zd[k - 1, 0]
        dy = zd[k, 1] - zd[k - 1, 1]
        v = math.sqrt(dx * dx + dy * dy) / dt
        ratio = (lr / dt) * (zd[k, 2] - zd[k - 1, 2]) / max(v, 1e-6)
        ud[k, 0] = v
        ud[k, 1] = math.asin(min(max(ratio, -1.0), 1.0))
    ud[0, 0] = ud[1, 0]
    ud[0, 1] = ud[1, 1]
    for k in range(n):
        for i in range(2):
            ud[k, i] = min(max(ud[k, i], u_min[i]), u_max[i])
    return ud


@njit(cache=True, nogil=True)
def heading_normals(head: FloatArray, pos_n: IntArray, ax: FloatArray) -> FloatArray:
    """sin and cos [2, N] of the desired headings; the tracking rows' normals n = (-sin, cos) into A.

    pos_n: [N * 4] positions in A's data of (k, side, x|y), both sides holding the same normal.
    """
    n = head.size
    sc = np.empty((2, n))
    for k in range(n):
        s = math.sin(head[k])
        c = math.cos(head[k])
        sc[0, k] = s
        sc[1, k] = c
        for side in range(2):
            ax[pos_n[4 * k + 2 * side]] = -s
            ax[pos_n[4 * k + 2 * side + 1]] = c
    return sc


@njit(cache=True, nogil=True)
def fill_qp(
    zbar: FloatArray,
    ubar: FloatArray,
    hv: FloatArray,
    zd: FloatArray,
    ud: FloatArray,
    sin_cos: FloatArray,
    u_last: FloatArray,
    e_max: float,
    q2: FloatArray,
    lin: FloatArray,
    pos: IntArray,
    rows: IntArray,
    bound_lo: FloatArray,
    bound_hi: FloatArray,
    ax: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    q: FloatArray,
    x_ws: FloatArray,
    scaled: bool,
    a_fac: FloatArray,
    e: FloatArray,
    q_fac: FloatArray,
    lo_fin: BoolArray,
    hi_fin: BoolArray,
    ax_s: FloatArray,
    lo_s: FloatArray,
    hi_s: FloatArray,
    q_s: FloatArray,
    d_inv: FloatArray,
    x_start: FloatArray,
) -> float:
    """Linearize the model about the guess and fill the QP's varying data in place (physical units).

    zbar [N + 1, 3], ubar [N, 2]: the guess (zbar_0 = z_0); hv [3]: the correction h per step;
    zd [N, 3], ud [N, 2]: desired states and inputs; sin_cos [2, N]: of the desired headings;
    q2 [5]: 2 Q (x, y, rho), 2 R (v, omega); lin [2]: dt, dt / l_r;
    pos: positions in A's data of B_k (k-major, B_ROWS/B_COLS order, 6 per step) then of A_k's
    entries (0, 2) and (1, 2) for k = 1..N-1; rows [5]: the first rows of the dynamics, input, rate
    and tracking blocks and the first slack variable; bound_lo/hi [N, 4]: u_min, u_max per step
    then the rate bounds (step 0's against the last command). With `scaled`, the scaled copies
    OSQP sees are refilled too (scale_qp), and the warm start's slack x_ws / D into x_start (whose
    steps stay zero).

    Dynamics rows: A_k dz_k + B_k du_k - dz_k+1 = -d_k, d_k = f(zbar_k, ubar_k) + h - zbar_k+1.
    Returns the cost the QP's objective leaves out: sum Q ez^2 + R eu^2 of the guess.
    """
    dt = lin[0]
    dt_lr = lin[1]
    n = ubar.shape[0]
    r_dyn, r_inp, r_rate, r_trk, isl = rows[0], rows[1], rows[2], rows[3], rows[4]
    const = 0.0
    nb = 6 * n
    for k in range(n):
        v = ubar[k, 0]
        om = ubar[k, 1]
        course = zbar[k, 2] + om
        cc = math.cos(course)
        sc = math.sin(course)
        so = math.sin(om)
        co = math.cos(om)
        # B_k: (0, 0) dt cc, (0, 1) -dt v sc, (1, 0) dt sc, (1, 1) dt v cc, (2, 0) dt so / lr, (2, 1) dt v co / lr
        b = 6 * k
        ax[pos[b]] = dt * cc
        ax[pos[b + 1]] = -(dt * sc * v)
        ax[pos[b + 2]] = dt * sc
        ax[pos[b + 3]] = dt * cc * v
        ax[pos[b + 4]] = dt_lr * so
        ax[pos[b + 5]] = dt_lr * co * v
        if k >= 1:  # A_k: (0, 2) -dt v sc, (1, 2) dt v cc
            a = nb + 2 * (k - 1)
            ax[pos[a]] = -(dt * sc * v)
            ax[pos[a + 1]] = dt * cc * v
        # -d_k = zbar_k+1 - zbar_k - h - dt (v cc, v sc, v so / lr)
        r = r_dyn + 3 * k
        d0 = zbar[k + 1, 0] - zbar[k, 0] - hv[0] - dt * cc * v
        d1 = zbar[k + 1, 1] - zbar[k, 1] - hv[1] - dt * sc * v
        d2 = zbar[k + 1, 2] - zbar[k, 2] - hv[2] - dt_lr * so * v
        lo[r] = d0
        hi[r] = d0
        lo[r + 1] = d1
        hi[r + 1] = d1
        lo[r + 2] = d2
        hi[r + 2] = d2
        # the cost's linear term: 2 Q (zbar - z_d), 2 R (ubar - u_d)
        for i in range(3):
            ez = zbar[k + 1, i] - zd[k, i]
            q[3 * k + i] = q2[i] * ez
            const += 0.5 * q2[i] * ez * ez
        for i in range(2):
            eu = ubar[k, i] - ud[k, i]
            q[3 * n + 2 * k + i] = q2[3 + i] * eu
            const += 0.5 * q2[3 + i] * eu * eu
            # input bounds as steps from the guess
            lo[r_inp + 2 * k + i] = bound_lo[k, i] - ubar[k, i]
            hi[r_inp + 2 * k + i] = bound_hi[k, i] - ubar[k, i]
            # rates: du_min <= (ubar_k + du_k) - (ubar_k-1 + du_k-1); k = 0 against the last command
            prev = u_last[i] if k == 0 else ubar[k - 1, i]
            dub = ubar[k, i] - prev
            lo[r_rate + 2 * k + i] = bound_lo[k, 2 + i] - dub
            hi[r_rate + 2 * k + i] = bound_hi[k, 2 + i] - dub
        # tracking: n . (zbar_k + dz_k - p_d,k) within +-(e_max + s_k), n = (-sin, cos)
        npd = -cross_track(zbar[k + 1, 0] - zd[k, 0], zbar[k + 1, 1] - zd[k, 1], sin_cos, k)
        hi[r_trk + 2 * k] = npd + e_max
        lo[r_trk + 2 * k + 1] = npd - e_max
        # the warm start's slack: the guess's excess over the bound (zero steps leave it there)
        x_ws[isl + k] = max(abs(npd) - e_max, 0.0)
        if scaled:
            x_start[isl + k] = x_ws[isl + k] * d_inv[isl + k]
    if scaled:
        scale_qp(ax, lo, hi, q, a_fac, e, q_fac, lo_fin, hi_fin, ax_s, lo_s, hi_s, q_s)
    return const


@njit(cache=True, nogil=True)
def scale_qp(
    ax: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    q: FloatArray,
    a_fac: FloatArray,
    e: FloatArray,
    q_fac: FloatArray,
    lo_fin: BoolArray,
    hi_fin: BoolArray,
    ax_s: FloatArray,
    lo_s: FloatArray,
    hi_s: FloatArray,
    q_s: FloatArray,
) -> None:
    """The scaled copies OSQP sees (the infinite bounds keep the -inf / +inf written at set-up)."""
    for j in range(ax.size):
        ax_s[j] = ax[j] * a_fac[j]
    for i in range(lo.size):
        if lo_fin[i]:
            lo_s[i] = lo[i] * e[i]
        if hi_fin[i]:
            hi_s[i] = hi[i] * e[i]
    for j in range(q.size):
        q_s[j] = q[j] * q_fac[j]


@njit(cache=True, nogil=True)
def rollout(z0: FloatArray, u: FloatArray, hv: FloatArray, dt: float, lr: float) -> FloatArray:
    """z_0 .. z_N [N + 1, 3] of the nominal model plus h under inputs u [N, 2] (vehicle.model.step's Euler steps)."""
    n = u.shape[0]
    out = np.empty((n + 1, 3))
    x, y, rho = z0[0], z0[1], z0[2]
    out[0, 0] = x
    out[0, 1] = y
    out[0, 2] = rho
    for k in range(n):
        v = u[k, 0]
        om = u[k, 1]
        course = rho + om
        x += dt * v * math.cos(course) + hv[0]
        y += dt * v * math.sin(course) + hv[1]
        rho += v * math.sin(om) * (dt / lr) + hv[2]
        out[k + 1, 0] = x
        out[k + 1, 1] = y
        out[k + 1, 2] = rho
    return out


@njit(cache=True, nogil=True)
def merit(
    z: FloatArray,
    u: FloatArray,
    zd: FloatArray,
    ud: FloatArray,
    qd: FloatArray,
    rd: FloatArray,
    sin_cos: FloatArray,
    e_max: float,
    l1: float,
    l2: float,
) -> float:
    """J of a dynamically feasible trajectory z [N + 1, 3], u [N, 2], the slacks at their optimal values."""
    n = u.shape[0]
    j = 0.0
    for k in range(n):
        ex = z[k + 1, 0] - zd[k, 0]
        ey = z[k + 1, 1] - zd[k, 1]
        er = z[k + 1, 2] - zd[k, 2]
        j += ex * ex * qd[0] + ey * ey * qd[1] + er * er * qd[2]
        ev = u[k, 0] - ud[k, 0]
        eo = u[k, 1] - ud[k, 1]
        j += ev * ev * rd[0] + eo * eo * rd[1]
        sl = max(abs(cross_track(ex, ey, sin_cos, k)) - e_max, 0.0)
        j += l1 * sl + l2 * sl * sl
    return j


@njit(cache=True, nogil=True)
def shift_plan(
    zp: FloatArray, up: FloatArray, dt: float, lr: float, frac: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    """The plan zp [N + 1, 3], up [N, 2] `frac` of a step on (the time since it was made over dt):
    interpolated between its steps, the last input held and the last state stepped with it."""
    n = up.shape[0]
    ubar = np.empty_like(up)
    zbar = np.empty_like(zp)
    keep = 1.0 - frac  # a * x + b * y: exactly y at frac 1
    for k in range(n - 1):
        ubar[k, 0] = keep * up[k, 0] + frac * up[k + 1, 0]
        ubar[k, 1] = keep * up[k, 1] + frac * up[k + 1, 1]
    ubar[n - 1, 0] = up[n - 1, 0]
    ubar[n - 1, 1] = up[n - 1, 1]
    for k in range(n):
        for i in range(3):
            zbar[k, i] = keep * zp[k, i] + frac * zp[k + 1, i]
    v = up[n - 1, 0]
    om = up[n - 1, 1]
    x, y, rho = zp[n, 0], zp[n, 1], zp[n, 2]
    course = rho + om
    step = frac * dt
    zbar[n, 0] = x + step * v * math.cos(course)
    zbar[n, 1] = y + step * v * math.sin(course)
    zbar[n, 2] = rho + step * v * math.sin(om) / lr
    return zbar, ubar


@njit(cache=True, nogil=True)
def rebase(zbar: FloatArray, z0: FloatArray) -> None:
    """Start the plan at z0: its headings moved by the whole turns between them, zbar_0 = z0 (in place)."""
    shift_turns(zbar, z0[2])
    for i in range(3):
        zbar[0, i] = z0[i]


@njit(cache=True, nogil=True)
def trial_step(
    z0: FloatArray,
    ubar: FloatArray,
    direction: FloatArray,
    alpha: float,
    hv: FloatArray,
    zd: FloatArray,
    ud: FloatArray,
    qd: FloatArray,
    rd: FloatArray,
    sin_cos: FloatArray,
    e_max: float,
    l1: float,
    l2: float,
    dt: float,
    lr: float,
) -> tuple[FloatArray, FloatArray, float, float]:
    """The inputs ubar + alpha direction (direction: [2 N], flat), their rollout from z0, its J
    (merit) and max |direction|."""
    n = ubar.shape[0]
    u_try = np.empty_like(ubar)
    d_max = 0.0
    for k in range(n):
        for i in range(2):
            d = direction[2 * k + i]
            d_max = max(d_max, abs(d))
            u_try[k, i] = ubar[k, i] + alpha * d
    z_try = rollout(z0, u_try, hv, dt, lr)
    return u_try, z_try, merit(z_try, u_try, zd, ud, qd, rd, sin_cos, e_max, l1, l2), d_max


@njit(cache=True, nogil=True)
def line_search(
    z0: FloatArray,
    ubar: FloatArray,
    direction: FloatArray,
    merit0: float,
    hv: FloatArray,
    zd: FloatArray,
    ud: FloatArray,
    qd: FloatArray,
    rd: FloatArray,
    sin_cos: FloatArray,
    e_max: float,
    l1: float,
    l2: float,
    dt: float,
    lr: float,
    tries: int,
) -> tuple[FloatArray, FloatArray, float, float, float, bool]:
    """Backtracking on the QP's input direction: alpha = 1, 1/2, ... (at most `tries`) until the
    rollout's J does not exceed merit0. Returns (inputs, states, J, alpha, max |direction|, found);
    when none descends, the last trial and found False."""
    alpha = 1.0
    u_try, z_try, c_try, d_max = trial_step(
        z0, ubar, direction, alpha, hv, zd, ud, qd, rd, sin_cos, e_max, l1, l2, dt, lr
    )
    for _ in range(tries - 1):
        if c_try <= merit0 + 1e-12 * abs(merit0):
            return u_try, z_try, c_try, alpha, d_max, True
        alpha *= 0.5
        u_try, z_try, c_try, d_max = trial_step(
            z0, ubar, direction, alpha, hv, zd, ud, qd, rd, sin_cos, e_max, l1, l2, dt, lr
        )
    return u_try, z_try, c_try, alpha, d_max, c_try <= merit0 + 1e-12 * abs(merit0)


@njit(cache=True, nogil=True)
def max_slack(z: FloatArray, zd: FloatArray, sin_cos: FloatArray, e_max: float) -> float:
    """The largest cross-track slack of states z [N + 1, 3]: the excess of |n . (p - p_d)| over e_max."""
    out = 0.0
    for k in range(zd.shape[0]):
        out = max(out, abs(cross_track(z[k + 1, 0] - zd[k, 0], z[k + 1, 1] - zd[k, 1], sin_cos, k)) - e_max)
    return out


@njit(cache=True, nogil=True)
def tick_setup(
    z0: FloatArray,
    zd: FloatArray,
    turn_zd: bool,
    ud_in: FloatArray,
    prev_states: FloatArray,
    prev_inputs: FloatArray,
    hv: FloatArray,
    dt: float,
    lr: float,
    u_min: FloatArray,
    u_max: FloatArray,
    pos_n: IntArray,
    ax: FloatArray,
    frac: float = 1.0,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """A tick's start, in one call: (guess states, guess inputs, u_d, sin and cos of the headings).

    zd [N, 3]: the desired states (the tick's own copy; with `turn_zd` its headings are moved
    by the whole turns between its first one and z0's, in place); ud_in: the caller's u_d, or
    [0, 2] to derive it (feed_forward); prev_states/inputs: the previous plan, or [0, 3]/[0, 2]
    when there is none (the guess is then a rollout of u_d), shifted by `frac` of a step (the
    time between ticks over dt); the normals of the desired headings go into A (heading_normals).
    """
    if turn_zd:
        shift_turns(zd, z0[2])
    ud = feed_forward(zd, dt, lr, u_min, u_max) if ud_in.shape[0] == 0 else ud_in
    if prev_inputs.shape[0] == 0:
        ubar = ud.copy()
        zbar = rollout(z0, ubar, hv, dt, lr)
    else:
        zbar, ubar = shift_plan(prev_states, prev_inputs, dt, lr, frac)
        rebase(zbar, z0)
    return zbar, ubar, ud, heading_normals(zd[:, 2], pos_n, ax)


@njit(cache=True, nogil=True)
def take_solution(
    sx: FloatArray, sy: FloatArray, d: FloatArray, shift: IntArray, fac: FloatArray, y_next: FloatArray, dual: bool
) -> tuple[FloatArray, bool]:
    """OSQP's solution in physical units (x = D x~) and whether it is finite; with `dual`, the
    next warm start's shifted dual into y_next (gather_scaled)."""
    x = np.empty_like(sx)
    finite = True
    for j in range(sx.size):
        x[j] = sx[j] * d[j]
        if not math.isfinite(x[j]):
            finite = False
    if dual and finite:
        gather_scaled(sy, shift, fac, y_next)
    return x, finite


@njit(cache=True, nogil=True)
def apply_step(zbar: FloatArray, ubar: FloatArray, x: FloatArray, iu: int, isl: int) -> float:
    """RTI: the guess moved by the QP's steps x (in place); returns the largest slack (>= 0)."""
    n = ubar.shape[0]
    for k in range(n):
        for i in range(3):
            zbar[k + 1, i] += x[3 * k + i]
        for i in range(2):
            ubar[k, i] += x[iu + 2 * k + i]
    s_max = 0.0
    for k in range(n):
        s_max = max(s_max, x[isl + k])
    return s_max


@njit(cache=True, nogil=True)
def gather_scaled(src: FloatArray, idx: IntArray, fac: FloatArray, out: FloatArray) -> None:
    """out[i] = src[idx[i]] fac[i] (the shifted dual of the next warm start, in OSQP's scaled rows)."""
    for i in range(idx.size):
        out[i] = src[idx[i]] * fac[i]
