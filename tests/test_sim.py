"""The closed loop in MuJoCo: standing, trotting, MCTS walking, the controller under vmap, the
run's figures, and clear errors for bad configs and models."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mcts_gait import cli
from mpc_jax.config import ConfigError
from mpc_jax.reference import Command
from mpc_jax.robot import RobotParams
from sim import controller, figures, loop, metrics, robot
from sim.config import load_run_config

FORWARD = 0.3


@pytest.fixture(scope="module")
def trot_run():
    """1 s standing, then 2 s of a 1.4 Hz trot at 0.3 m/s (no pushes)."""
    config = load_run_config(overrides=[
        "sim.gait=trot", "sim.settle_time=1.0", "sim.duration=3.0", "sim.push.force=0"])
    simulation = loop.Simulation(config)
    simulation.warm_up()
    return simulation, simulation.run()


@pytest.fixture(scope="module")
def mcts_simulation():
    """2 s of MCTS walking at 0.3 m/s with a small planner (M = 3 rollouts)."""
    config = load_run_config(overrides=[
        "sim.gait=mcts", "sim.settle_time=0.3", "sim.duration=2.3", "sim.push.force=0",
        "planner.rollouts=3", "planner.max_expansions=16"])
    simulation = loop.Simulation(config, seed=3)
    simulation.warm_up()
    return simulation


def test_robot_stands(trot_run):
    simulation, log = trot_run
    standing = log.time < 1.0
    height = simulation.setup.robot.standing_height
    assert np.all(log.contact[standing]) and np.all(log.touching[standing])
    assert np.max(np.abs(log.com[standing, 2] - height)) < 0.02
    assert np.max(np.abs(log.euler[standing, :2])) < 0.02
    late = standing & (log.time > 0.7)
    assert np.max(np.linalg.norm(log.velocity[late], axis=1)) < 0.02


def test_trot_walks_forward_without_falling(trot_run):
    _, log = trot_run
    assert not log.fell
    walking = log.time >= 1.0
    assert log.com[-1, 0] - log.com[walking][0, 0] > 0.35        # 0.6 m commanded
    assert abs(np.mean(log.velocity[log.time >= 1.5, 0]) - FORWARD) < 0.08
    assert np.max(np.abs(log.com[:, 1])) < 0.1
    # Diagonal pairs: FL with RR, FR with RL; each leg swings.
    assert np.array_equal(log.contact[walking, 0], log.contact[walking, 3])
    assert np.array_equal(log.contact[walking, 1], log.contact[walking, 2])
    assert 0.5 < np.mean(log.contact[walking]) < 0.7                # duty factor 0.6


def test_mcts_walks_forward_and_is_reproducible(mcts_simulation):
    log = mcts_simulation.run()
    assert not log.fell
    assert log.com[-1, 0] - log.com[0, 0] > 0.3
    assert len(log.plan_times) == 25 and log.fallbacks == 0        # 2 s at 12.5 Hz
    walking = log.time >= 0.3
    assert not np.all(log.contact[walking])                          # it steps
    again = mcts_simulation.run()
    np.testing.assert_array_equal(again.contact, log.contact)
    np.testing.assert_array_equal(again.com, log.com)


def test_controller_under_vmap_matches_one_robot_at_a_time(trot_run):
    simulation, _ = trot_run
    setup, cfg = simulation.setup, simulation.config.controller
    limits = jnp.asarray(simulation.index.torque_limits)
    simulation.reset()
    mujoco.mj_step1(simulation.model, simulation.data)
    first = simulation.measure()
    second = first._replace(time=first.time + np.float32(0.37),
                            state=first.state + np.float32([0, 0, -0.01, 0.1, -0.05, 0,
                                                            0.03, -0.02, 0, 0.1, 0, 0]))
    command = Command.create(FORWARD, height=setup.robot.standing_height)
    states = [controller.init_state(setup), controller.init_state(setup)]
    gaits = [controller.trot(first.time, 1.4, 0.6, setup.mpc.dt),
             controller.trot(second.time - 0.2, 2.0, 0.6, setup.mpc.dt)]

    def step(state, measurement, gait):
        state = controller.update_phase(state, gait, measurement, simulation.config.sim.timestep)
        state = controller.mpc_step(state, measurement, gait, command, setup)
        return state, controller.leg_torques(state, measurement, gait, command, setup, cfg,
                                             limits)

    stack = lambda *trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    batched = jax.jit(jax.vmap(step))(stack(*states), stack(first, second), stack(*gaits))
    # The batched QP solve rounds differently in float32 (same iterations and status); forces
    # agree to 0.1 N, 0.04 % of the robot's weight.
    for i, measurement in enumerate((first, second)):
        (state, torques) = jax.jit(step)(states[i], measurement, gaits[i])
        pick = jax.tree.map(lambda x, i=i: np.asarray(x[i]), batched)
        for a, b in zip(jax.tree.leaves(state.phase), jax.tree.leaves(pick[0].phase),
                        strict=True):
            np.testing.assert_allclose(b, a, atol=1e-6)
        np.testing.assert_array_equal(pick[0].mpc_status, state.mpc_status)
        np.testing.assert_allclose(pick[0].forces, state.forces, atol=0.1)
        np.testing.assert_allclose(pick[0].mpc_cost, state.mpc_cost, rtol=1e-3)
        np.testing.assert_allclose(pick[1], torques, atol=0.1)


def test_swing_trajectory_is_smooth_and_reaches_its_apex():
    start, end = jnp.array([0.0, 0.0, 0.02]), jnp.array([0.1, 0.02, 0.04])
    for s, expected in ((0.0, start), (1.0, end)):
        position, velocity = controller.swing_trajectory(start, end, s, 0.3, 0.08)
        np.testing.assert_allclose(position, expected, atol=1e-7)
        np.testing.assert_allclose(velocity, 0.0, atol=1e-7)
    middle, _ = controller.swing_trajectory(start, end, 0.5, 0.3, 0.08)
    np.testing.assert_allclose(middle[2], 0.03 + 0.08, atol=1e-7)
    # The velocity is the time derivative of the position (s = t / duration).
    eps, duration = 1e-3, 0.3
    for s in (0.2, 0.45, 0.8):
        ahead, _ = controller.swing_trajectory(start, end, s + eps, duration, 0.08)
        behind, _ = controller.swing_trajectory(start, end, s - eps, duration, 0.08)
        _, velocity = controller.swing_trajectory(start, end, s, duration, 0.08)
        np.testing.assert_allclose(velocity, (ahead - behind) / (2 * eps * duration), rtol=1e-3,
                                   atol=1e-4)


def test_push_response_of_a_known_velocity_profile():
    dt = 0.001
    time = np.arange(0.0, 6.0, dt)
    lateral = np.where(time < 3.0, 0.0, np.where(time < 3.1, 6.0 * (time - 3.0),
                                                  0.6 * np.exp(-(time - 3.1) / 0.2)))
    zeros = np.zeros((len(time), 3))
    velocity = zeros.copy()
    velocity[:, 1] = lateral
    log = loop.Log(time=time, com=zeros, velocity=velocity, euler=zeros,
                   contact=np.ones((len(time), 4), bool), touching=np.ones((len(time), 4), bool),
                   command=zeros, pushing=(time >= 3.0) & (time < 3.1), mpc_cost=np.zeros(0),
                   mpc_status=np.zeros(0), push_times=[3.0], plan_times=[], plan_expansions=[],
                   plan_status=[], fallbacks=0, timeouts=0, fell=False, fall_time=None,
                   seconds=0.0)
    config = load_run_config()
    (response,) = metrics.push_responses(log, config)
    assert response["peak_lateral_velocity"] == pytest.approx(0.6, abs=1e-3)
    # 0.6 exp(-t / 0.2) falls below 0.05 m/s 0.2 ln 12 s after the peak, 0.1 s after the push.
    assert response["recovery_time"] == pytest.approx(0.1 + 0.2 * np.log(12), abs=0.01)


def test_figures_and_metrics_of_a_run(trot_run, tmp_path):
    simulation, log = trot_run
    written = figures.write_figures(log, str(tmp_path), simulation.config.sim.timestep)
    assert [os.path.basename(p) for p in written] == ["gait.png", "velocity.png"]
    assert all(os.path.getsize(p) > 10_000 for p in written)
    result = metrics.metrics(log, simulation.config)
    assert not result["fell"] and result["pushes"] == []
    assert result["mpc_solves"] == 750 and result["mean_tracking_cost"] > 0
    json.dumps(result)


def test_srb_parameters_of_the_shipped_model_are_the_defaults():
    model = robot.load_spec().compile()
    computed, defaults = robot.srb_params(model), RobotParams()
    for field in dataclasses.fields(RobotParams):
        np.testing.assert_allclose(getattr(computed, field.name), getattr(defaults, field.name),
                                   atol=1e-3, err_msg=field.name)


def test_bad_config_and_bad_model_are_clear_errors(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("sim:\n  durration: 3\n")
    with pytest.raises(ConfigError, match=r"unknown key 'sim.durration'; did you mean "
                                          r"'sim.duration'"):
        load_run_config(path)
    with pytest.raises(ConfigError, match="sim.gait must be 'mcts' or 'trot'"):
        load_run_config(overrides=["sim.gait=walk"])
    with pytest.raises(ConfigError, match="must look like section.key=value"):
        load_run_config(overrides=["sim.duration"])
    assert cli.main(["run", "--config", str(path), "--no-progress"]) == 2
    assert "unknown key 'sim.durration'" in capsys.readouterr().err

    missing = tmp_path / "missing.yaml"
    missing.write_text("model: nowhere/robot.xml\n")
    with pytest.raises(robot.ModelError, match="robot model not found: .*nowhere/robot.xml"):
        loop.Simulation(load_run_config(missing))

    renamed = tmp_path / "renamed.xml"
    with open(robot.DEFAULT_MJCF) as f:
        renamed.write_text(f.read().replace('name="FL_foot"', 'name="FL_toe"'))
    with pytest.raises(robot.ModelError, match="no body named 'FL_foot'"):
        robot.index(robot.load_spec(renamed).compile())
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(robot.ModelError, match="cannot load the robot model"):
        robot.load_spec(broken)
