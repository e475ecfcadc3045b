"""The condensed MPC QP: cost consistency, contact handling, footholds, shared batches."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpc_jax import admm, condensed, footholds, reference, srb
from mpc_jax.reference_solvers import clarabel_solve, osqp_solve
from mpc_jax.robot import RobotParams

ROBOT = RobotParams()
CONFIG = condensed.MPCConfig(horizon=8)
MPC_SOLVER = dict(rho=3e-5, adaptive_rho_interval=10)


def random_problem(rng, horizon=CONFIG.horizon):
    state = np.array([0, 0, 0.35, 0.3, 0, 0, 0, 0, 0, 0, 0, 0.0])
    state += rng.normal(size=12) * [0.02, 0.02, 0.02, 0.2, 0.3, 0.1, 0.05, 0.05, 0.1, 0.3, 0.3,
                                    0.3]
    state = jnp.asarray(state)
    command = reference.Command.create(forward=rng.uniform(0, 0.5), lateral=rng.uniform(-0.1, 0.1),
                                       yaw_rate=rng.uniform(-0.3, 0.3))
    ref = reference.reference_trajectory(state, command, horizon, CONFIG.dt)
    feet = footholds.nominal_feet(state, ROBOT) + jnp.asarray(rng.normal(size=(4, 3)) * [0.03,
                                                                                         0.03, 0])
    contact = jnp.asarray(rng.random(4) < 0.6)
    schedule = jnp.asarray(rng.random((horizon, 4)) < 0.6)
    return condensed.Problem(state, ref, contact, feet), schedule


@functools.partial(jax.jit, static_argnames=("config",))
def build(problem, schedule, config=CONFIG):
    return condensed.build_qp(problem, schedule, ROBOT, config)


def test_tracking_cost_of_the_rollout_equals_the_qp_objective():
    @jax.jit
    def step_by_step_cost(problem, schedule, delta, offset):
        """P̃ of Eq. 1 from the states rolled out one step at a time (no condensing)."""
        body = srb.RigidBody.from_robot(ROBOT)
        feet = footholds.foot_positions(schedule, problem.contact, problem.feet, problem.state,
                                        problem.reference, ROBOT, CONFIG.foothold)
        forces_ref = condensed.force_reference(schedule, body)
        model = condensed.linear_model(problem.reference, feet, forces_ref, body, CONFIG.dt)
        states = condensed.rollout(problem.state, delta, model)
        return condensed.tracking_cost(states, offset + delta, problem.reference, forces_ref,
                                       CONFIG)

    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(5):
            problem, schedule = random_problem(rng)
            qp = build(problem, schedule)
            for delta in (jnp.asarray(rng.normal(size=qp.q.shape) * 10.0),
                          admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u).x):
                direct = step_by_step_cost(problem, schedule, delta, qp.offset)
                assert float(qp.cost(delta)) == pytest.approx(float(direct), rel=1e-9)


def test_wrench_prediction_equals_the_condensed_per_step_model():
    """free and S through the wrenches (one prediction per problem) against the per-step
    Jacobians of the full dynamics at each schedule's feet, every state component."""
    rng = np.random.default_rng(6)
    with jax.enable_x64(True):
        body = srb.RigidBody.from_robot(ROBOT)
        for _ in range(3):
            problem, _ = random_problem(rng)
            prediction = condensed.wrench_prediction(problem, ROBOT, CONFIG)
            for schedule in jnp.asarray(rng.random((3, CONFIG.horizon, 4)) < 0.6):
                feet = footholds.foot_positions(schedule, problem.contact, problem.feet,
                                                problem.state, problem.reference, ROBOT,
                                                CONFIG.foothold)
                forces = condensed.force_reference(schedule, body)
                expected = condensed.condense(problem.state, condensed.linear_model(
                    problem.reference, feet, forces, body, CONFIG.dt))
                positions = problem.reference[:-1, 0:3]
                got = condensed.force_prediction(
                    prediction, srb.contact_wrench(positions, forces, feet),
                    condensed.wrench_jacobian(positions, feet))
                np.testing.assert_allclose(got.free, expected.free, rtol=1e-10, atol=1e-10)
                np.testing.assert_allclose(got.S, expected.S, rtol=1e-10, atol=1e-12)


def test_solution_gives_swing_feet_no_force_and_stays_in_the_friction_pyramid():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        problem, schedule = random_problem(rng)
        qp = build(problem, schedule)
        sol = admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u, eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)
        assert int(sol.status) == admm.Status.SOLVED
        forces = np.asarray(qp.forces(sol.x))                  # [N, 4, 3]
    stance = np.asarray(schedule)
    mu, weight = CONFIG.friction, ROBOT.mass * ROBOT.gravity
    assert np.abs(forces[~stance]).max() < 1e-4
    fx, fy, fz = forces[..., 0], forces[..., 1], forces[..., 2]
    assert np.all(fz >= -1e-4) and np.all(fz <= weight + 1e-4)
    assert np.all(np.abs(fx) <= mu * fz + 1e-4) and np.all(np.abs(fy) <= mu * fz + 1e-4)


def test_optimal_forces_improve_on_the_gravity_split():
    rng = np.random.default_rng(2)
    problem, schedule = random_problem(rng)
    qp = build(problem, schedule)
    sol = admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u, **MPC_SOLVER)
    assert float(qp.cost(sol.x)) < float(qp.constant)


def test_feet_that_touch_down_move_to_their_foothold():
    rng = np.random.default_rng(3)
    problem, _ = random_problem(rng)
    problem = problem._replace(contact=jnp.array([False, True, True, True]))
    schedule = np.ones((CONFIG.horizon, 4), bool)
    schedule[:3, 0] = False          # FL in swing now, lands at step 3
    schedule[2:5, 1] = False         # FR lifts at step 2, lands at step 5
    feet = footholds.foot_positions(jnp.asarray(schedule), problem.contact, problem.feet,
                                    problem.state, problem.reference, ROBOT, CONFIG.foothold)
    target = lambda k: footholds.foothold(problem.reference[k], problem.state[3:6],  # noqa: E731
                                          ROBOT, CONFIG.foothold)
    np.testing.assert_allclose(feet[3:, 0], np.broadcast_to(target(3)[0], feet[3:, 0].shape),
                               atol=1e-6)
    np.testing.assert_allclose(feet[:2, 1], np.broadcast_to(problem.feet[1], (2, 3)), atol=1e-6)
    np.testing.assert_allclose(feet[5:, 1], np.broadcast_to(target(5)[1], feet[5:, 1].shape),
                               atol=1e-6)
    np.testing.assert_allclose(feet[:, 2], np.broadcast_to(problem.feet[2], feet[:, 2].shape),
                               atol=1e-6)
    # The foothold lies ahead of the hip by half a stance of the reference velocity.
    ahead = target(3)[0] - footholds.nominal_feet(problem.reference[3], ROBOT)[0]
    capture = np.clip(CONFIG.foothold.capture_gain * np.sqrt(
        float(problem.reference[3, 2]) / ROBOT.gravity) * (problem.state[3:6]
                                                          - problem.reference[3, 3:6]),
        -CONFIG.foothold.max_offset, CONFIG.foothold.max_offset)
    expected = 0.5 * CONFIG.foothold.stance_time * problem.reference[3, 3:6] + capture
    np.testing.assert_allclose(ahead[:2], expected[:2], atol=1e-6)


def test_force_reference_carries_the_weight():
    schedule = jnp.array([[1, 0, 0, 1], [1, 1, 1, 1], [0, 0, 0, 0], [0, 1, 0, 0]], bool)
    forces = condensed.force_reference(schedule, srb.RigidBody.from_robot(ROBOT))
    totals = np.asarray(forces.sum(axis=1))
    weight = ROBOT.mass * ROBOT.gravity
    np.testing.assert_allclose(totals[:, 2], [weight, weight, 0.0, weight], rtol=1e-6)
    assert np.all(np.asarray(forces)[~np.asarray(schedule)] == 0.0)


def test_shared_qps_equal_exact_qps_when_schedules_agree():
    rng = np.random.default_rng(4)
    with jax.enable_x64(True):
        problem, schedule = random_problem(rng)
        schedules = jnp.stack([schedule] * 3)
        shared = condensed.build_shared_qps(problem, schedules, ROBOT, CONFIG)
        exact = build(problem, schedule)
    np.testing.assert_allclose(shared.P, exact.P, rtol=1e-9, atol=1e-9)
    for i in range(3):
        np.testing.assert_allclose(shared.q[i], exact.q, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(shared.u[i], exact.u)
        assert float(shared.constant[i]) == pytest.approx(float(exact.constant), rel=1e-9)


def test_every_condensed_qp_is_feasible_at_zero_force_and_bounded():
    """What lets the planner's rollouts skip the infeasibility certificates
    (``evaluators.rollout_solver``): zero forces (ΔU = −U_ref) meet every row, and a linear
    objective in any direction has a finite minimum over the constraints (Clarabel, P = 0)."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        problem, schedule = random_problem(rng)
        qp = jax.tree.map(np.asarray, build(problem, schedule))
        A = np.asarray(admm.BlockDiagonal(qp.A.blocks).todense())
        rows = A @ -qp.offset
        assert np.all(qp.l - 1e-9 * np.abs(qp.l) <= rows + 1e-6)
        assert np.all(rows <= qp.u + 1e-9 * np.abs(qp.u) + 1e-6)
        direction = rng.normal(size=qp.q.shape)
        bounded = clarabel_solve(np.zeros_like(qp.P), direction, A, qp.l, qp.u)
        assert bounded.status == "solved" and np.isfinite(bounded.objective)


def test_random_mpc_qps_agree_with_osqp_and_clarabel():
    """200 condensed QPs of random states and schedules (horizon 8: 96 forces, 160 rows)."""
    rng = np.random.default_rng(5)
    draws = [random_problem(rng) for _ in range(200)]
    problems = jax.tree.map(lambda *a: jnp.stack(a), *[d[0] for d in draws])
    schedules = jnp.stack([d[1] for d in draws])
    with jax.enable_x64(True):
        qps = jax.vmap(build)(problems, schedules)
        sol = admm.solve(qps.P, qps.q, admm.BlockDiagonal(qps.A.blocks), qps.l, qps.u,
                         eps_abs=1e-6, eps_rel=1e-6, max_iter=20000, **MPC_SOLVER)
        costs = np.asarray(qps.cost(sol.x))
    assert np.all(np.asarray(sol.status) == admm.Status.SOLVED)
    for i in range(len(draws)):
        qp = jax.tree.map(lambda a, i=i: np.asarray(a[i]), qps)
        A = admm.BlockDiagonal(qp.A.blocks)
        for ref in (clarabel_solve(qp.P, qp.q, A, qp.l, qp.u),
                    osqp_solve(qp.P, qp.q, A, qp.l, qp.u, eps_abs=1e-6, eps_rel=1e-6,
                               max_iter=20000)):
            assert ref.status == "solved"
            reference_cost = ref.objective + float(qp.constant)
            assert abs(costs[i] - reference_cost) <= 1e-3 * abs(reference_cost)
    # float32, at the MPC's settings (eps 1e-3): the tracking cost within 2 % of Clarabel's.
    first = jax.tree.map(lambda a: np.asarray(a[:50]), qps)
    as32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    sol32 = admm.solve(as32(first.P), as32(first.q), admm.BlockDiagonal(as32(first.A.blocks)),
                       as32(first.l), as32(first.u), **MPC_SOLVER)
    assert sol32.x.dtype == jnp.float32
    x = np.asarray(sol32.x, np.float64)
    for i in range(50):
        cost = 0.5 * x[i] @ first.P[i] @ x[i] + first.q[i] @ x[i] + first.constant[i]
        ref = clarabel_solve(first.P[i], first.q[i], admm.BlockDiagonal(first.A.blocks[i]),
                             first.l[i], first.u[i])
        reference_cost = ref.objective + float(first.constant[i])
        assert abs(cost - reference_cost) <= 0.02 * abs(reference_cost)
