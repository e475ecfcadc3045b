"""The closed loop in MuJoCo: standing, trotting, MCTS walking, the controller under vmap, the
run's figures, and clear errors for bad configs and models."""

import dataclasses
import json
import os
from types import SimpleNamespace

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
from sim.log import LogError, LogReader, LogWriter

FORWARD = 0.3


def steps(log) -> SimpleNamespace:
    """The whole ``steps`` stream of a (short) run's log, as attributes."""
    return SimpleNamespace(**log.read("steps"))


@pytest.fixture(scope="module")
def trot_run(tmp_path_factory):
    """1 s standing, then 2 s of a 1.4 Hz trot at 0.3 m/s (no pushes)."""
    config = load_run_config(overrides=[
        "sim.gait=trot", "sim.settle_time=1.0", "sim.duration=3.0", "sim.push.force=0"])
    simulation = loop.Simulation(config)
    simulation.warm_up()
    return simulation, simulation.run(str(tmp_path_factory.mktemp("trot") / "log"))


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
    simulation, run_log = trot_run
    log = steps(run_log)
    standing = log.time < 1.0
    height = simulation.setup.robot.standing_height
    assert np.all(log.contact[standing]) and np.all(log.touching[standing])
    assert np.max(np.abs(log.com[standing, 2] - height)) < 0.02
    assert np.max(np.abs(log.euler[standing, :2])) < 0.02
    late = standing & (log.time > 0.7)
    assert np.max(np.linalg.norm(log.velocity[late], axis=1)) < 0.02


def test_trot_walks_forward_without_falling(trot_run):
    _, run_log = trot_run
    assert not run_log.summary["fell"] and run_log.summary["complete"]
    log = steps(run_log)
    walking = log.time >= 1.0
    assert log.com[-1, 0] - log.com[walking][0, 0] > 0.35        # 0.6 m commanded
    assert abs(np.mean(log.velocity[log.time >= 1.5, 0]) - FORWARD) < 0.08
    assert np.max(np.abs(log.com[:, 1])) < 0.1
    # Diagonal pairs: FL with RR, FR with RL; each leg swings.
    assert np.array_equal(log.contact[walking, 0], log.contact[walking, 3])
    assert np.array_equal(log.contact[walking, 1], log.contact[walking, 2])
    assert 0.5 < np.mean(log.contact[walking]) < 0.7                # duty factor 0.6


def test_mcts_walks_forward_and_is_reproducible(mcts_simulation, tmp_path):
    run_log = mcts_simulation.run(str(tmp_path / "first"))
    assert not run_log.summary["fell"]
    log, plans = steps(run_log), run_log.read("plans")
    assert log.com[-1, 0] - log.com[0, 0] > 0.3
    assert len(plans["time"]) == 25 and not plans["fallback"].any()  # 2 s at 12.5 Hz
    walking = log.time >= 0.3
    assert not np.all(log.contact[walking])                          # it steps
    again = steps(mcts_simulation.run(str(tmp_path / "again")))
    np.testing.assert_array_equal(again.contact, log.contact)
    np.testing.assert_array_equal(again.com, log.com)


def test_a_run_and_a_users_own_plan_use_the_programs_the_warm_up_compiled(mcts_simulation,
                                                                           tmp_path):
    """The loop hands the planner its root uncommitted (committed arrays are another program to
    jit), so the run compiles nothing and a plan the user calls from a root of their own is the
    run's compiled planner; a root the controller computed committed to the host (as it is
    where a GPU is the default device) reaches the planner uncommitted."""
    committed_root = jax.device_put(jnp.ones(3), jax.devices("cpu")[0])
    assert committed_root.committed
    assert not loop._on_planner_device({"state": committed_root})["state"].committed
    from mcts_gait.bench_qp import walking_root
    from mcts_jax import search
    programs = (search._plan_jit._cache_size(), mcts_simulation._control._cache_size(),
                mcts_simulation._problem._cache_size())
    mcts_simulation.run(str(tmp_path / "run"))
    problem, timers = walking_root(mcts_simulation.setup)
    result = search.plan(jax.random.key(1), search.Root(problem, timers),
                         config=mcts_simulation.config.planner, setup=mcts_simulation.setup)
    assert int(result.status) == search.Status.CAPPED           # its 16 expansions
    assert np.isfinite(float(result.cost))
    assert (search._plan_jit._cache_size(), mcts_simulation._control._cache_size(),
            mcts_simulation._problem._cache_size()) == programs


def test_planner_roots_hold_the_executed_phase_timers(mcts_simulation, tmp_path):
    """Each logged root's timers are the time since that leg's executed contact last changed
    (read off the steps stream), so a swing begun on a tree step reads 0.24 s, not 0.239 s, when
    it may touch down; the executed swings respect the minimum swing time."""
    from mcts_gait import bench_objective

    run_log = mcts_simulation.run(str(tmp_path / "run"))
    log, roots = steps(run_log), run_log.read("roots")
    assert len(roots["time"]) == 25
    for i, now in enumerate(roots["time"]):
        before = log.time < now - 1e-9
        for leg in range(4):
            contact = log.contact[before, leg]
            changes = np.flatnonzero(contact[1:] != contact[:-1])
            assert roots["contact"][i, leg] == contact[-1]
            if not len(changes):
                continue                  # the stance since the start: no phase change to time
            began = log.time[before][changes[-1] + 1]
            timer = roots["stance_time" if contact[-1] else "swing_time"][i, leg]
            assert abs(timer - (now - began)) < 1e-4, (now, leg, timer, now - began)
    walking = log.contact[log.time >= 0.3]
    for leg in range(4):
        edges = np.flatnonzero(np.diff(walking[:, leg].astype(int)))
        swings = [b - a for a, b in zip(edges[:-1], edges[1:], strict=True)
                  if not walking[a + 1, leg]]
        assert swings and min(swings) >= 240 - 1                        # physics steps of 1 ms
    rebuilt = bench_objective.logged_roots(str(tmp_path / "run"), mcts_simulation.setup)
    assert len(rebuilt) == 25
    np.testing.assert_allclose(rebuilt[3][1].problem.state, roots["state"][3])
    reference = np.asarray(rebuilt[3][1].problem.reference)        # the commanded walk
    np.testing.assert_allclose(np.linalg.norm(reference[:, 3:5], axis=1), FORWARD, rtol=1e-5)
    np.testing.assert_allclose(reference[:, 2], roots["height"][3], rtol=1e-6)
    with pytest.raises(LogError, match="no planner root within 0.5 s after a push"):
        bench_objective.logged_roots(str(tmp_path / "run"), mcts_simulation.setup, after_push=0.5)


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


def _synthetic_log(folder, time, lateral, push_times, flush_seconds=0.7):
    """A log of a robot standing still but for a lateral velocity profile, written through the
    writer (small chunks, so that windows cross chunk boundaries)."""
    writer = LogWriter(str(folder), 0.001, flush_seconds=flush_seconds, capacity=2)
    pushes = list(push_times)
    for t, v in zip(time, lateral, strict=True):
        if pushes and t >= pushes[0]:
            writer.event("pushes", time=pushes.pop(0))
        writer.step(time=t, com=(0.0, 0.0, 0.3), velocity=(0.0, v, 0.0), euler=(0.0, 0.0, 0.0),
                    contact=(True,) * 4, touching=(True,) * 4, command=(0.0, 0.0, 0.0),
                    pushing=False)
    writer.close(fell=False, fall_time=None, interrupted=False, seconds=0.0)
    return LogReader(str(folder))


def test_push_response_of_a_known_velocity_profile(tmp_path):
    dt = 0.001
    time = np.arange(6000) * dt
    lateral = np.where(time < 3.0, 0.0, np.where(time < 3.1, 6.0 * (time - 3.0),
                                                  0.6 * np.exp(-(time - 3.1) / 0.2)))
    log = _synthetic_log(tmp_path, time, lateral, [3.0])
    (response,) = metrics.push_responses(log, dt)
    assert response["peak_lateral_velocity"] == pytest.approx(0.6, abs=1e-3)
    # 0.6 exp(-t / 0.2) falls below 0.05 m/s 0.2 ln 12 s after the peak, 0.1 s after the push.
    assert response["recovery_time"] == pytest.approx(0.1 + 0.2 * np.log(12), abs=0.01)
    assert not response["still_recovering"]


def test_a_push_the_run_ended_on_is_still_recovering_not_unrecovered(tmp_path):
    dt = 0.001
    time = np.arange(3300) * dt                      # ends 0.2 s after the push at 3.0 s
    lateral = np.where(time < 3.0, 0.0, 0.5)
    (response,) = metrics.push_responses(_synthetic_log(tmp_path, time, lateral, [3.0]), dt)
    assert response["recovery_time"] is None and response["still_recovering"]


def test_streamed_push_windows_equal_the_whole_run_computation(tmp_path):
    """Windows read chunk by chunk (with the smoothing margin) give exactly the figures of the
    whole, in-memory signal, also across chunk boundaries."""
    dt = 0.001
    rng = np.random.default_rng(0)
    time = np.arange(9500) * dt
    lateral = np.convolve(rng.normal(0, 0.2, len(time)), np.ones(30) / 30, mode="same")
    pushes = [1.0, 4.0, 7.0]
    log = _synthetic_log(tmp_path, time, lateral.astype(np.float32), pushes)
    streamed = metrics.push_responses(log, dt)
    lateral32 = lateral.astype(np.float32).astype(np.float64)
    run_end = time[-1] + dt
    whole = [metrics.push_response(time, lateral32, s, e, dt, run_end)
             for s, e in zip(pushes, pushes[1:] + [run_end], strict=True)]
    assert streamed == whole


def test_log_reader_reads_windows_and_names_a_damaged_chunk(tmp_path):
    time = np.arange(2500) * 0.001
    log = _synthetic_log(tmp_path, time, np.zeros(len(time)), [])
    assert [len(c["time"]) for c in log.chunks("steps")] == [700, 700, 700, 400]
    window = log.read("steps", 0.65, 1.45)
    np.testing.assert_allclose(window["time"], time[650:1450])
    np.testing.assert_allclose(log.read("steps", stride=100)["time"], time[::100])
    assert log.summary["records"]["steps"] == 2500 and log.summary["complete"]
    damaged = log.chunk_paths("steps")[1]
    with open(damaged, "r+b") as f:
        f.truncate(100)
    with pytest.raises(LogError, match="damaged log chunk .*steps-000001.npz"):
        LogReader(str(tmp_path)).read("steps")
    with pytest.raises(LogError, match="no run log"):
        LogReader(str(tmp_path / "nowhere"))


def test_figures_and_metrics_of_a_run(trot_run, tmp_path):
    simulation, log = trot_run
    written = figures.write_figures(log, str(tmp_path), simulation.config.sim.timestep)
    assert [os.path.basename(p) for p in written] == ["gait.png", "velocity.png"]
    assert all(os.path.getsize(p) > 10_000 for p in written)
    result = metrics.metrics(log, simulation.config)
    assert not result["fell"] and result["pushes"] == [] and not result["interrupted"]
    assert result["mpc_solves"] == 750 and result["mean_tracking_cost"] > 0
    assert result["duration"] == 3.0
    assert result["nonfinite_states"] == result["nonfinite_forces"] == 0
    # The streamed figures are those of the whole run held in memory.
    whole, mpc = steps(log), log.read("mpc")
    walking = whole.time >= 1.0
    assert result["mean_forward_velocity"] == pytest.approx(
        whole.velocity[walking, 0].astype(np.float64).mean(), rel=1e-9)
    assert result["mean_tracking_cost"] == pytest.approx(
        np.mean(mpc["cost"][mpc["time"] >= 1.0]), rel=1e-6)
    assert result["distance"] == pytest.approx(whole.com[-1, 0] - whole.com[0, 0])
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
    with pytest.raises(ConfigError, match="sim.gait must be 'mcts', 'policy' or 'trot'"):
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


def test_run_memory_does_not_grow_with_its_length_and_the_log_does_on_disk(trot_run, tmp_path):
    """Python-heap peak of a 1.5 s and a 3.5 s run (traced): the records are on disk, not in RAM."""
    import tracemalloc
    simulation, _ = trot_run
    peaks, sizes = [], []
    for duration in (1.5, 3.5):
        config = dataclasses.replace(simulation.config, sim=dataclasses.replace(
            simulation.config.sim, duration=duration))
        short = loop.Simulation(config)
        short._control = simulation._control                       # compiled
        folder = tmp_path / f"log{duration:g}"
        tracemalloc.start()
        log = short.run(str(folder))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert log.summary["records"]["steps"] == round(duration / 0.001)
        sizes.append(sum(os.path.getsize(p) for p in folder.iterdir()))
    assert sizes[1] > 2.0 * sizes[0]                  # the log grows with the run, on disk …
    assert peaks[1] - peaks[0] < 0.25 * peaks[0]      # … and the run's heap does not


def test_a_push_starts_when_a_swinging_foot_reaches_the_phase_not_past_it():
    """Hand-worked push trigger (steps of 1 ms, pushes every 100 steps after a 10-step settle,
    50 % of the swing): a foot already at 70 % when the interval ends does not trigger it; the
    push starts at the first step a foot reaches 50 %, and a new swing (fraction 0 after −1)
    triggers a 0 % push."""
    from sim import schedule

    half = schedule.Push.create(150.0, 0.005, 0.1, 0.5, 0.001)
    timing = schedule.init_schedule(10, half)
    fractions = {109: [0.69, -1, -1, 0.69], 110: [0.7, -1, -1, 0.7], 111: [0.71, -1, -1, 0.71],
                 112: [-1, 0.0, 0.0, -1], 113: [-1, 0.49, 0.49, -1], 114: [-1, 0.5, 0.5, -1],
                 115: [-1, 0.51, 0.51, -1]}
    starts = []
    for step, fraction in fractions.items():
        timing, started, pushing = schedule.push_update(
            timing, jnp.asarray(step), jnp.asarray(True), jnp.asarray(fraction), half)
        starts.append(bool(started))
    assert starts == [False, False, False, False, False, True, False]
    assert bool(pushing) and int(timing.push_end) == 114 + 5 and int(timing.next_push) == 214
    zero = schedule.Push.create(150.0, 0.005, 0.1, 0.0, 0.001)
    timing = schedule.init_schedule(10, zero)
    started = []
    for step, fraction in ((109, [0.69, -1, -1, 0.69]), (110, [0.7, -1, -1, 0.7]),
                           (111, [-1, 0.0, 0.0, -1])):
        timing, now, _ = schedule.push_update(timing, jnp.asarray(step), jnp.asarray(True),
                                              jnp.asarray(fraction), zero)
        started.append(bool(now))
    assert started == [False, False, True]
