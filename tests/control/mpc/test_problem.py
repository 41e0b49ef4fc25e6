"""The QP structure and the in-place linearization agree with the nominal model."""

from __future__ import annotations

import numpy as np
import pytest

from control.mpc import kernels as kern
from control.mpc.problem import A_COLS, A_ROWS, B_COLS, B_ROWS, build_structure
from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc
from control.reference import arc
from vehicle.model import jacobians, step
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams


@pytest.mark.parametrize("horizon", [2, 5, 30])
def test_structure_sizes_and_maps(horizon: int) -> None:
    st = build_structure(horizon)
    assert (st.n, st.m) == (6 * horizon, 10 * horizon)
    a = st.a_matrix()
    assert a.shape == (st.m, st.n)
    assert a.has_sorted_indices
    # the varying entries are distinct positions of the data array
    pos = np.concatenate((st.a_pos_a, st.a_pos_b, st.a_pos_n))
    assert np.unique(pos).size == pos.size
    assert pos.max() < a.nnz


def _desired(rng: np.random.Generator, n_h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    zd = rng.normal(size=(n_h, 3))
    ud = np.column_stack((rng.uniform(0, 20, n_h), rng.uniform(-0.3, 0.3, n_h)))
    return zd, ud, np.stack((np.sin(zd[:, 2]), np.cos(zd[:, 2])))


def test_linearization_matches_model_jacobians() -> None:
    params = PASSENGER_CAR
    settings = MpcSettings(horizon_steps=8, dt=0.1)
    mpc = Mpc(params, settings)
    rng = np.random.default_rng(1)
    n_h = settings.horizon_steps
    zbar = rng.normal(size=(n_h + 1, 3))
    zbar[0, :2] = 0.0
    ubar = np.column_stack((rng.uniform(0, 20, n_h), rng.uniform(-0.3, 0.3, n_h)))
    h = np.array([0.01, -0.02, 0.003])
    zd, ud, sin_cos = _desired(rng, n_h)
    mpc._fill(zbar, ubar, h, zd, ud, sin_cos)
    st = mpc.structure
    a_mat = st.a_matrix(mpc._ax).toarray()
    a_ref, b_ref = jacobians(zbar[:-1], ubar, settings.dt, params.cg_to_rear)
    for k in range(n_h):
        rows = slice(3 * k, 3 * k + 3)
        np.testing.assert_allclose(a_mat[rows, st.iu + 2 * k : st.iu + 2 * k + 2], b_ref[k], atol=1e-12)
        np.testing.assert_allclose(a_mat[rows, 3 * k : 3 * k + 3], -np.eye(3), atol=1e-12)
        if k >= 1:
            np.testing.assert_allclose(a_mat[rows, 3 * (k - 1) : 3 * k][A_ROWS, A_COLS], a_ref[k][A_ROWS, A_COLS])
    assert B_ROWS.size == B_COLS.size == 6
    # the variables are steps from the guess: the bound is minus the guess's defect, so zero steps
    # satisfy every dynamics row exactly when the guess is a rollout of the model
    zbar_next = step(zbar[:-1], ubar, settings.dt, params.cg_to_rear) + h
    np.testing.assert_allclose(mpc._l[: 3 * n_h], (zbar[1:] - zbar_next).ravel(), atol=1e-12)
    rollout = zbar.copy()
    for k in range(n_h):
        rollout[k + 1] = step(rollout[k], ubar[k], settings.dt, params.cg_to_rear) + h
    mpc._fill(rollout, ubar, h, zd, ud, sin_cos)
    np.testing.assert_allclose(mpc._l[: 3 * n_h], 0.0, atol=1e-12)
    np.testing.assert_allclose(mpc._u[: 3 * n_h], mpc._l[: 3 * n_h])


def test_filled_cost_and_bounds_are_the_problem_at_a_step_from_the_guess() -> None:
    """The compiled fill against the problem's definition: for any step (dz, du, s) from the guess,
    the QP's objective is the cost of the stepped trajectory and its rows are the physical bounds."""
    params = PASSENGER_CAR
    settings = MpcSettings(horizon_steps=7, dt=0.1)
    mpc = Mpc(params, settings)
    st = mpc.structure
    rng = np.random.default_rng(7)
    n_h = settings.horizon_steps
    zbar = rng.normal(size=(n_h + 1, 3))
    ubar = np.column_stack((rng.uniform(0, 20, n_h), rng.uniform(-0.3, 0.3, n_h)))
    zd, ud, sin_cos = _desired(rng, n_h)
    qd, rd = np.array([3.0, 2.0, 5.0]), np.array([0.7, 40.0])
    mpc._px[st.iz : st.iu] = np.tile(2.0 * qd, n_h)
    mpc._px[st.iu : st.isl] = np.tile(2.0 * rd, n_h)
    mpc._q2[:] = np.concatenate((2.0 * qd, 2.0 * rd))
    mpc._e_max = e_max = 0.4
    mpc._u_last = u_last = np.array([9.0, 0.05])
    np.testing.assert_allclose(kern.heading_normals(zd[:, 2], st.a_pos_n, mpc._ax), sin_cos, atol=1e-15)  # into A
    mpc._fill(zbar, ubar, np.zeros(3), zd, ud, sin_cos)
    a = st.a_matrix(mpc._ax)
    for _ in range(5):
        x = rng.normal(scale=0.3, size=st.n)
        dz, du, sl = x[st.iz : st.iu].reshape(n_h, 3), x[st.iu : st.isl].reshape(n_h, 2), x[st.isl :]
        z, u = zbar[1:] + dz, ubar + du
        j_qp = 0.5 * x @ (mpc._px * x) + mpc._q @ x + mpc._const
        j = ((z - zd) ** 2 * qd).sum() + ((u - ud) ** 2 * rd).sum()
        j += settings.slack_l1 * sl.sum() + settings.slack_l2 * (sl * sl).sum()
        assert j_qp == pytest.approx(j, rel=1e-12)
        ax = a @ x
        # inputs: l <= du <= u is u_min <= ubar + du <= u_max, the slip's per step within the speed
        # caps at the guess's speeds (cap_kernels.cap_bounds, tested there)
        lo, hi = ax - mpc._l, mpc._u - ax
        inp = slice(st.r_inp, st.r_rate)
        u_min, u_max = mpc._bound_lo[:, :2], mpc._bound_hi[:, :2]
        np.testing.assert_array_equal(u_min[:, 0], 0.0)
        np.testing.assert_array_equal(u_max[:, 0], params.max_speed)
        assert np.all(u_min[:, 1] >= -mpc._slip_max) and np.all(u_max[:, 1] <= mpc._slip_max)
        np.testing.assert_allclose(lo[inp], (u - u_min).ravel(), atol=1e-12)
        np.testing.assert_allclose(hi[inp], (u_max - u).ravel(), atol=1e-12)
        # rates: the change of the stepped input, the first against the last applied command
        rate = np.diff(np.vstack((u_last, u)), axis=0)
        rates = slice(st.r_rate, st.r_trk)
        np.testing.assert_allclose(lo[rates], (rate - mpc._bound_lo[:, 2:]).ravel(), atol=1e-12)
        np.testing.assert_allclose(hi[rates], (mpc._bound_hi[:, 2:] - rate).ravel(), atol=1e-12)
        # tracking: n . (p - p_d) - s <= e_max and n . (p - p_d) + s >= -e_max, n = (-sin, cos)
        e = -sin_cos[0] * (z[:, 0] - zd[:, 0]) + sin_cos[1] * (z[:, 1] - zd[:, 1])
        trk = ax[st.r_trk : st.r_slk].reshape(n_h, 2)
        np.testing.assert_allclose(trk[:, 0] - mpc._u[st.r_trk : st.r_slk : 2], e - sl - e_max, atol=1e-12)
        np.testing.assert_allclose(trk[:, 1] - mpc._l[st.r_trk + 1 : st.r_slk : 2], e + sl + e_max, atol=1e-12)


def test_sparsity_never_changes_between_ticks() -> None:
    mpc = Mpc(MODEL_CAR)
    path = arc(3.0, 2.0)
    z = np.zeros(3)
    mpc.reset((1.0, 0.0))
    mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1))
    indices = mpc.structure.a_indices.copy()
    nnz = mpc._ax.size
    for _ in range(3):
        r = mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1), w=0.3)
        assert not r.fallback
        assert mpc._ax.size == nnz
    np.testing.assert_array_equal(mpc.structure.a_indices, indices)


@pytest.mark.parametrize("params", [MODEL_CAR, PASSENGER_CAR], ids=lambda p: p.name)
def test_fixed_scaling_equilibrates_the_constraints(params: VehicleParams) -> None:
    mpc = Mpc(params)
    mpc.reset((1.0, 0.0))
    z = np.zeros(3)
    mpc.step(z, arc(10.0, 2.0).desired_trajectory(z, 1.0, 30, 0.1))
    st = mpc.structure
    sc = mpc._scaling
    assert sc is not None
    raw = np.abs(st.a_matrix(mpc._ax).toarray())
    scaled = np.abs(st.a_matrix(mpc._ax_s).toarray())
    np.testing.assert_allclose(scaled, sc.e[:, None] * raw * sc.d[None, :], atol=1e-12)
    # the KKT matrix [[P, A'], [A, 0]]: its column inf-norms spread widely, and near one once scaled
    raw_cols = np.maximum(raw.max(axis=0), mpc._px)
    scaled_cols = np.maximum(scaled.max(axis=0), mpc._px_s / sc.c)
    assert raw_cols.max() / raw_cols.min() > 20.0
    assert scaled_cols.max() < 1.0 + 1e-6 and scaled_cols.min() > 0.2
    rows = scaled.max(axis=1)
    assert rows.max() < 1.0 + 1e-6 and rows.min() > 0.2


@pytest.mark.parametrize("params", [MODEL_CAR, PASSENGER_CAR], ids=lambda p: p.name)
def test_fixed_scaling_and_osqp_scaling_give_the_same_plan(params: VehicleParams) -> None:
    z = np.zeros(3)
    plans = []
    for settings in (MpcSettings(), MpcSettings(qp_scaling="osqp", osqp_check_dualgap=True)):
        mpc = Mpc(params, settings)
        mpc.reset((1.0, 0.0))
        r = mpc.step(z, arc(10.0, 2.0).desired_trajectory(z, 1.0, 30, 0.1), w=0.4)
        assert not r.fallback
        plans.append(r.inputs)
    np.testing.assert_allclose(plans[0], plans[1], atol=5e-3)
