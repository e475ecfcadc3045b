"""The SRB model: kinematics, equilibrium, and its linear discrete model against integration."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpc_jax import footholds, srb
from mpc_jax.robot import RobotParams

ROBOT = RobotParams()


def skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def rk4(f, x, h, steps):
    """Integrates ẋ = f(x) over h with ``steps`` classical Runge-Kutta steps."""
    dt = h / steps

    def step(_, x):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return jax.lax.fori_loop(0, steps, step, x)


@jax.jit
def integrate_srb(x, u, feet, h):
    body = srb.RigidBody.from_robot(ROBOT)
    return rk4(lambda x: srb.dynamics(x, u, feet, jnp.ones(4), body), x, h, 200)


def test_euler_rates_reproduce_body_angular_velocity():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(10):
            euler = rng.uniform(-0.5, 0.5, 3)
            omega = rng.normal(size=3)
            rates = np.asarray(srb.euler_rate_matrix(jnp.asarray(euler))) @ omega
            eps = 1e-6
            dR = (np.asarray(srb.rotation_matrix(jnp.asarray(euler + eps * rates)))
                  - np.asarray(srb.rotation_matrix(jnp.asarray(euler - eps * rates)))) / (2 * eps)
            R = np.asarray(srb.rotation_matrix(jnp.asarray(euler)))
            np.testing.assert_allclose(dR, R @ skew(omega), atol=1e-7)
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_standing_robot_with_quarter_weight_per_foot_is_an_equilibrium():
    # Quarter weight per foot balances only a robot whose feet are symmetric about the CoM.
    robot = dataclasses.replace(ROBOT, hip_offsets=tuple(
        (sx * 0.24, sy * 0.05, 0.0) for sx in (1, -1) for sy in (1, -1)))
    with jax.enable_x64(True):
        body = srb.RigidBody.from_robot(robot)
        state = jnp.zeros(12).at[2].set(robot.standing_height).at[8].set(0.3)
        feet = footholds.nominal_feet(state, robot)
        forces = jnp.tile(jnp.array([0.0, 0.0, robot.mass * robot.gravity / 4]), (4, 1))
        rate = srb.dynamics(state, forces, feet, jnp.ones(4), body)
        np.testing.assert_allclose(rate, np.zeros(12), atol=1e-12)
        A, B, c = srb.linearize(state, forces, feet, body)
        np.testing.assert_allclose(A @ state + B @ forces.reshape(-1) + c, np.zeros(12),
                                   atol=1e-12)


def test_swing_feet_forces_are_ignored_by_the_dynamics():
    body = srb.RigidBody.from_robot(ROBOT)
    state = jnp.zeros(12).at[2].set(0.35)
    feet = footholds.nominal_feet(state, ROBOT)
    forces = jnp.ones((4, 3)) * 50.0
    contact = jnp.array([1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(srb.dynamics(state, forces, feet, contact, body),
                               srb.dynamics(state, forces * contact[:, None], feet, jnp.ones(4),
                                            body), atol=1e-5)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_discrete_linear_model_matches_integration_and_improves_with_dt(seed):
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        body = srb.RigidBody.from_robot(ROBOT)
        reference = jnp.array([0, 0, 0.35, 0.3, 0, 0, 0, 0, 0.2, 0, 0, 0.4])
        feet = footholds.nominal_feet(reference, ROBOT) + rng.normal(size=(4, 3)) * [0.03, 0.03, 0]
        nominal = jnp.tile(jnp.array([0.0, 0.0, ROBOT.mass * ROBOT.gravity / 4]), (4, 1))
        A, B, c = srb.linearize(reference, nominal, feet, body)
        scale = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.02, 0.02, 0.02, 0.1, 0.1, 0.1])
        errors, relative = {}, {}
        for delta in (1.0, 0.5):
            dx = rng.normal(size=12) * scale * delta
            du = rng.normal(size=12) * 5.0 * delta
            x0 = reference + dx
            u = nominal.reshape(-1) + du
            for h in (0.04, 0.02, 0.01):
                Ad, Bd, cd = srb.discretize(A, B, c, h)
                linear = Ad @ x0 + Bd @ u + cd
                exact = integrate_srb(x0, u, feet, h)
                errors[delta, h] = float(np.linalg.norm(linear - exact))
                relative[delta, h] = errors[delta, h] / float(np.linalg.norm(exact - x0))
        for delta in (1.0, 0.5):
            # The one-step error is small relative to the motion over the step, and shrinks
            # with the step (the linearisation holds the model of the step's start).
            assert max(relative[delta, h] for h in (0.04, 0.02, 0.01)) < 0.1
            assert errors[delta, 0.01] < errors[delta, 0.02] < errors[delta, 0.04]
        # Smaller deviations from the linearisation point give smaller errors.
        for h in (0.04, 0.01):
            assert errors[0.5, h] < errors[1.0, h]


def test_zero_order_hold_is_exact_for_a_linear_system():
    with jax.enable_x64(True):
        A = jnp.array([[0.0, 1.0], [-4.0, -0.4]])
        B = jnp.array([[0.0], [1.0]])
        c = jnp.array([0.0, -1.0])
        Ad, Bd, cd = srb.discretize(A, B, c, 0.1)
        x0, u = jnp.array([0.3, -0.2]), jnp.array([0.5])
        exact = jax.jit(lambda x: rk4(lambda x: A @ x + B @ u + c, x, 0.1, 400))(x0)
        np.testing.assert_allclose(Ad @ x0 + Bd @ u + cd, exact, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-3, 0.04, 1.0, 10.0, 60.0])
def test_the_transition_matches_scipy_expm(scale):
    """(e^{A dt}, ∫₀^dt e^{Aτ} dτ) against SciPy's expm of the augmented matrix, in float64
    and float32, for ‖A dt‖₁ from 1e-4 to about 100 (its squarings: 0 to 8)."""
    import scipy.linalg
    rng = np.random.default_rng(round(scale * 1000))
    A, dt, n = rng.normal(size=(12, 12)) * scale, 0.04, 12
    augmented = np.zeros((2 * n, 2 * n))
    augmented[:n, :n], augmented[:n, n:] = A, np.eye(n)
    exp = scipy.linalg.expm(augmented * dt)
    expected = (exp[:n, :n], exp[:n, n:])
    for x64, rtol in ((True, 1e-12), (False, 2e-5)):
        with jax.enable_x64(x64):
            dtype = jnp.float64 if x64 else jnp.float32
            result = jax.jit(srb.transition, static_argnums=1)(jnp.asarray(A, dtype), dt)
        for got, want in zip(result, expected, strict=True):
            assert got.dtype == dtype
            error = np.max(np.abs(np.asarray(got, np.float64) - want)) / np.max(np.abs(want))
            assert error < rtol, (x64, error)


def test_a_transition_beyond_the_squarings_is_nan_not_wrong():
    A = np.diag(np.full(12, 4e3))                      # ‖A dt‖₁ = 160 > 2^(MAX_SQUARINGS − 1)
    Ad, integral = srb.transition(jnp.asarray(A, jnp.float32), 0.04)
    assert np.all(np.isnan(Ad)) and np.all(np.isnan(integral))
    Ad, _ = srb.transition(jnp.asarray(A / 2, jnp.float32), 0.04)    # 80: still exact
    np.testing.assert_allclose(np.diag(Ad), np.exp(80.0), rtol=1e-4)
