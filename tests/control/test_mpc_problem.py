"""The QP structure and the in-place linearization agree with the nominal model."""

from __future__ import annotations

import numpy as np
import pytest

from control.mpc import Mpc, MpcSettings
from control.mpc_problem import A_COLS, A_ROWS, B_COLS, B_ROWS, build_structure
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
    mpc._linearize(zbar, ubar, h)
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
    mpc._linearize(rollout, ubar, h)
    np.testing.assert_allclose(mpc._l[: 3 * n_h], 0.0, atol=1e-12)
    np.testing.assert_allclose(mpc._u[: 3 * n_h], mpc._l[: 3 * n_h])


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
