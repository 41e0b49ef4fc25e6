import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle.model import derivative, jacobians, max_slip, slip_to_steer, steer_to_slip, step
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams

PARAMS = (MODEL_CAR, PASSENGER_CAR)
finite = st.floats(min_value=-3.0, max_value=3.0)


def test_straight_line_along_heading() -> None:
    z = step([1.0, 2.0, math.pi / 2], [5.0, 0.0], 0.1, PASSENGER_CAR.cg_to_rear)
    np.testing.assert_allclose(z, [1.0, 2.5, math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
def test_constant_steer_drives_the_kinematic_circle(params: VehicleParams) -> None:
    # The centre of mass circles at radius sqrt(l_r^2 + (L / tan(delta))^2).
    delta = 0.8 * params.max_steer
    omega = float(steer_to_slip(delta, params))
    expected_radius = math.hypot(params.cg_to_rear, params.wheelbase / math.tan(delta))
    dt, v = 1e-3, 1.0
    z = np.zeros(3)
    points = []
    steps = int(0.5 * math.pi * expected_radius / (v * dt))  # a quarter circle
    for _ in range(steps):
        z = step(z, [v, omega], dt, params.cg_to_rear)
        points.append(z[:2])
    xy = np.array(points)
    centre = np.array([-expected_radius * math.sin(omega), expected_radius * math.cos(omega)])
    radii = np.linalg.norm(xy - centre, axis=1)
    np.testing.assert_allclose(radii, expected_radius, rtol=2e-3)
    assert z[2] == pytest.approx(steps * dt * v / expected_radius, rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    z=st.tuples(finite, finite, st.floats(-7.0, 7.0)),
    v=st.floats(-5.0, 40.0),
    omega=st.floats(-0.5, 0.5),
    dt=st.floats(0.005, 0.2),
)
def test_jacobians_match_finite_differences(z: tuple[float, float, float], v: float, omega: float, dt: float) -> None:
    lr = PASSENGER_CAR.cg_to_rear
    z0, u0 = np.array(z), np.array([v, omega])
    a, b = jacobians(z0, u0, dt, lr)
    eps = 1e-6
    for i in range(3):
        dz = np.zeros(3)
        dz[i] = eps
        col = (step(z0 + dz, u0, dt, lr) - step(z0 - dz, u0, dt, lr)) / (2 * eps)
        np.testing.assert_allclose(a[:, i], col, atol=1e-6)
    for j in range(2):
        du = np.zeros(2)
        du[j] = eps
        col = (step(z0, u0 + du, dt, lr) - step(z0, u0 - du, dt, lr)) / (2 * eps)
        np.testing.assert_allclose(b[:, j], col, atol=1e-6)


def test_model_broadcasts_over_a_horizon() -> None:
    lr = MODEL_CAR.cg_to_rear
    z = np.zeros((30, 3))
    u = np.column_stack([np.linspace(0, 2, 30), np.linspace(-0.2, 0.2, 30)])
    a, b = jacobians(z, u, 0.1, lr)
    assert a.shape == (30, 3, 3) and b.shape == (30, 3, 2)
    assert step(z, u, 0.1, lr).shape == (30, 3)
    np.testing.assert_allclose(derivative(z[3], u[3], lr), derivative(z, u, lr)[3])
    a3, b3 = jacobians(z[3], u[3], 0.1, lr)
    np.testing.assert_allclose(a[3], a3)
    np.testing.assert_allclose(b[3], b3)


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
def test_steer_and_slip_are_inverse(params: VehicleParams) -> None:
    delta = np.linspace(-params.max_steer, params.max_steer, 41)
    omega = steer_to_slip(delta, params)
    np.testing.assert_allclose(slip_to_steer(omega, params), delta, atol=1e-12)
    assert np.all(np.abs(omega) < np.abs(delta) + 1e-15)  # the CoM slips less than the wheel turns
    assert max_slip(params) == pytest.approx(float(steer_to_slip(params.max_steer, params)))
    assert float(steer_to_slip(0.0, params)) == 0.0
