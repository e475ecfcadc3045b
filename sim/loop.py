"""The closed loop in C MuJoCo at 1 kHz: measure, plan (12.5 Hz), MPC (250 Hz), leg control.

``Simulation(config).run(log_dir)`` streams the run's records to disk (``sim.log``) and returns a
reader of them; ``sim.metrics`` turns the log into the figures of ``metrics.json``. Gait sources:
a periodic trot, or the MCTS planner replanning from the executed contact state and timers (the
controller runs on the CPU, the planner on JAX's default device: ``--device gpu`` puts only the
planner on the GPU). A
plan that fails (status failed, or non-finite values) is replaced by the last valid plan, or a
trot when there is none, and counted as a fallback; a plan slower than the budget is counted
(with ``sim.realtime`` the budget is enforced by ``plan_with_budget`` instead, at the price of
reproducibility).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mcts_jax import evaluators, policy, search
from mpc_jax.mpc import MPCSetup
from mpc_jax.reference import Command
from sim import controller, robot, schedule
from sim.config import RunConfig
from sim.log import LogReader, LogWriter
from sim.terrain import Terrain


def _on_planner_device(tree):
    """``tree``'s arrays on JAX's default device, uncommitted (read back to the host, then put
    there as a user's arrays are): the planner's inputs."""
    return jax.device_put(jax.device_get(tree))


class Simulation:
    """One robot in C MuJoCo under the controller and a gait source (see the module doc)."""

    def __init__(self, config: RunConfig, seed: int = 0):
        self.config = config
        self.seed = seed
        self.terrain = Terrain(config.terrain)
        self.model, self.index, params = robot.compile_world(config.model or None, self.terrain,
                                                             config.sim.timestep)
        self.setup = MPCSetup(robot=params, mpc=config.mpc, solver=config.solver)
        self.data = mujoco.MjData(self.model)
        from train.train import load_for_planner
        value_fn, self.network_params, self.policy_fn = None, None, None
        if config.sim.value_function and config.sim.gait == "mcts":
            value_fn, self.network_params = load_for_planner(config.sim.value_function, "vf",
                                                             config.planner.depth)
        if config.sim.gait == "policy":
            self.policy_fn, self.network_params = load_for_planner(config.sim.policy, "ap",
                                                                   config.planner.depth)
        self.evaluator = evaluators.for_planner(config.planner, self.setup, value_fn) \
            if config.sim.gait == "mcts" else None
        self.late_evaluator = evaluators.late_for_planner(config.planner, value_fn)
        self._jacobian = np.zeros((3, self.model.nv))
        self._limits = jnp.asarray(self.index.torque_limits)
        self._build_functions()

    def _build_functions(self):
        setup, cfg, sim = self.setup, self.config.controller, self.config.sim
        dt = sim.timestep
        settle = int(schedule.steps(sim.settle_time, dt))
        push = schedule.Push.create(sim.push.force, sim.push.duration, sim.push.interval,
                                    sim.push.swing_phase, dt)

        @functools.partial(jax.jit, static_argnames="with_mpc")
        def control(state, timing, step, measurement, gait, command, with_mpc):
            """One controller step: (state, torques [4, 3], push schedule, push started,
            pushing, fallen)."""
            state = controller.update_phase(state, gait, measurement, dt)
            if with_mpc:
                state = controller.mpc_step(state, measurement, gait, command, setup)
            torques = controller.leg_torques(state, measurement, gait, command, setup, cfg,
                                             self._limits)
            fraction = controller.swing_fraction(state, gait, measurement.time, cfg)
            timing, started, pushing = schedule.push_update(
                timing, step, schedule.walking(step, settle), fraction, push)
            return (state, torques, timing, started, pushing,
                    schedule.fallen(measurement, sim.fall_height))

        # The 1 kHz controller (one small program per physics step) runs on the CPU, its
        # arguments committed there; the planner runs on JAX's default device (a GPU where there
        # is one). jit keys its cache on whether arguments are committed, so the root goes to the
        # planner uncommitted, on the default device (`_on_planner_device`): the run's planner is
        # then the program that a user's own ``search.plan`` call (of uncommitted arrays or of
        # numpy arrays) compiles, on a CPU-only machine and with a GPU alike.
        host = jax.devices("cpu")[0]

        def committed(function):
            if host == jax.devices()[0]:
                return function
            return functools.wraps(function)(
                lambda *args, **kwargs: function(*jax.device_put(args, host), **kwargs))

        self._control = committed(control)
        self._settle, self._push = settle, push
        self._problem = committed(jax.jit(functools.partial(controller.mpc_problem,
                                                             setup=setup)))

    # -- the physics side -------------------------------------------------------------------

    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        ground = self.terrain.height(0.0, 0.0)
        self.data.qpos[:] = robot.standing_qpos(self.model, self.index, ground)
        mujoco.mj_forward(self.model, self.data)

    def measure(self) -> controller.Measurement:
        """The controller's view of ``self.data`` (after ``mj_step1``)."""
        m, d, idx = self.model, self.data, self.index
        mujoco.mj_subtreeVel(m, d)
        base = idx.base_body
        euler = robot.euler_angles(d.xquat[base])
        omega = d.qvel[m.jnt_dofadr[m.body_jntadr[base]] + 3:][:3]
        com = d.subtree_com[base]
        state = np.concatenate([com, d.subtree_linvel[base], euler, omega])
        jacobians = np.zeros((4, 3, 3))
        velocities = np.zeros((4, 3))
        for leg in range(4):
            mujoco.mj_jacBody(m, d, self._jacobian, None, idx.foot_bodies[leg])
            jacobians[leg] = self._jacobian[:, idx.dof_joints[leg]]
            velocities[leg] = self._jacobian @ d.qvel
        return controller.Measurement(
            time=np.float32(d.time), state=state.astype(np.float32),
            feet=d.xpos[idx.foot_bodies].astype(np.float32),
            feet_velocity=velocities.astype(np.float32), jacobians=jacobians.astype(np.float32),
            bias=d.qfrc_bias[idx.dof_joints].astype(np.float32),
            ground=np.float32(self.terrain.height(com[0], com[1])))

    def touching(self) -> np.ndarray:
        """[4] bool: which feet touch anything in the physics now."""
        contacts = self.data.contact
        geoms = np.concatenate([contacts.geom1[:self.data.ncon], contacts.geom2[:self.data.ncon]])
        return np.isin(self.index.foot_geoms, geoms)

    # -- the loop ---------------------------------------------------------------------------

    def run(self, log_dir: str, progress_bar: bool = False, on_step=None) -> LogReader:
        """Simulates ``sim.duration`` seconds, streaming the records to ``log_dir``
        (``sim.log``); ``on_step(sim)`` is called after each step. Ctrl-C (KeyboardInterrupt)
        ends the run early: the log then holds the simulated part, marked ``interrupted``."""
        cfg = self.config.sim
        self.reset()
        state = controller.init_state(self.setup)
        stand = controller.make_gait(0.0, self.setup.mpc.dt, jnp.ones((1, 4), bool))
        gait, plan_gait = stand, None
        steps = int(round(cfg.duration / cfg.timestep))
        settle = self._settle
        timing = schedule.init_schedule(settle, self._push)
        fell, fall_time, interrupted = False, None, False
        key = jax.random.key(self.seed)
        bar = None
        if progress_bar:
            from tqdm import tqdm
            bar = tqdm(total=steps, unit="step", desc=f"{cfg.gait} {cfg.duration:g} s")
        base = self.index.base_body
        height = self.setup.robot.standing_height
        commands = {False: ((0.0, 0.0, 0.0), Command.create(height=height)),
                    True: ((cfg.forward, cfg.lateral, cfg.yaw_rate),
                           Command.create(cfg.forward, cfg.lateral, cfg.yaw_rate, height))}
        push_force = np.asarray(self._push.force)
        writer = LogWriter(log_dir, cfg.timestep)
        start_wall = time.perf_counter()
        try:
            for step in range(steps):
                mujoco.mj_step1(self.model, self.data)
                now = float(self.data.time)
                walking = schedule.walking(step, settle)
                command_values, command = commands[walking]
                measurement = self.measure()
                if walking and cfg.gait == "trot" and schedule.due(step, cfg.mpc_every):
                    gait = controller.trot(now, cfg.trot_frequency, cfg.trot_duty,
                                           self.setup.mpc.dt)
                if walking and cfg.gait != "trot" and schedule.due(step, cfg.plan_every):
                    phase = controller.phase_now(state, cfg.timestep)
                    writer.event("roots", time=now, state=measurement.state,
                                 feet=measurement.feet, contact=phase.contact,
                                 swing_time=phase.swing_time, stance_time=phase.stance_time,
                                 command=command_values,
                                 height=float(command.height + measurement.ground))
                    key, sub = jax.random.split(key)
                    gait, plan_gait, failed, seconds, result = self._replan(
                        sub, state, measurement, command, plan_gait, now)
                    writer.event("plans", time=now, seconds=seconds,
                                 expansions=int(result.expansions), status=int(result.status),
                                 fallback=failed, finite=bool(np.isfinite(result.cost)),
                                 predicted_cost=float(result.cost))
                with_mpc = schedule.due(step, cfg.mpc_every)
                state, torques, timing, started, pushing, fallen = self._control(
                    state, timing, jnp.asarray(step, jnp.int32), measurement, gait, command,
                    with_mpc=with_mpc)
                torques = np.asarray(torques)
                if with_mpc:
                    writer.event("mpc", time=now, cost=float(state.mpc_cost),
                                 status=int(state.mpc_status),
                                 finite=bool(np.all(np.isfinite(torques))
                                             and np.all(np.isfinite(state.forces))))
                self.data.ctrl[self.index.actuators.reshape(-1)] = torques.reshape(-1)
                if started:
                    writer.event("pushes", time=now)
                pushing = bool(pushing)
                self.data.xfrc_applied[base] = 0.0
                if pushing:
                    self.data.xfrc_applied[base, 0:3] = push_force
                mujoco.mj_step2(self.model, self.data)
                writer.step(time=now, com=measurement.state[0:3],
                            velocity=measurement.state[3:6], euler=measurement.state[6:9],
                            contact=np.asarray(state.phase.contact), touching=self.touching(),
                            command=command_values, pushing=pushing)
                if bar is not None and step % 50 == 0:
                    bar.update(50)
                if on_step is not None:
                    on_step(self)
                if fallen:
                    fell, fall_time = True, now
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
            writer.close(fell=fell, fall_time=fall_time, interrupted=interrupted,
                         seconds=time.perf_counter() - start_wall, timestep=cfg.timestep,
                         gait=cfg.gait, plan_budget=cfg.plan_budget, realtime=cfg.realtime)
        return LogReader(log_dir)

    def _replan(self, key, state, measurement, command, last_gait, now):
        """One plan from the executed contact state; returns (gait, plan gait, failed, seconds,
        result)."""
        cfg, planner = self.config.sim, self.config.planner
        root = _on_planner_device(search.Root(self._problem(state, measurement, command),
                                              controller.phase_now(state, cfg.timestep)))
        start = time.perf_counter()
        if self.policy_fn is not None:
            result = policy.plan(key, root, self.network_params, config=planner,
                                 setup=self.setup, policy_fn=self.policy_fn)
        elif cfg.realtime:
            result = search.plan_with_budget(key, root, self.network_params, config=planner,
                                             setup=self.setup, evaluator=self.evaluator,
                                             late_evaluator=self.late_evaluator,
                                             budget=cfg.plan_budget)
        else:
            result = search.plan(key, root, self.network_params, config=planner,
                                 setup=self.setup, evaluator=self.evaluator)
        result = jax.block_until_ready(result)
        seconds = time.perf_counter() - start
        failed = int(result.status) == search.Status.FAILED or not bool(
            np.isfinite(np.asarray(result.cost)))
        if not failed:
            gait = controller.make_gait(now, planner.tree_dt, result.sequence)
            return gait, gait, False, seconds, result
        if last_gait is not None:
            return last_gait, last_gait, True, seconds, result
        fallback = controller.trot(now, cfg.trot_frequency, cfg.trot_duty, self.setup.mpc.dt)
        return fallback, None, True, seconds, result

    def warm_up(self) -> float:
        """Compiles the jitted functions (and the planner) once; returns the seconds it took."""
        start = time.perf_counter()
        self.reset()
        mujoco.mj_step1(self.model, self.data)
        state = controller.init_state(self.setup)
        measurement = self.measure()
        command = Command.create(0.3, height=self.setup.robot.standing_height)
        gait = controller.trot(0.0, 1.4, 0.6, self.setup.mpc.dt)
        timing = schedule.init_schedule(self._settle, self._push)
        for with_mpc in (True, False):
            jax.block_until_ready(self._control(state, timing, jnp.asarray(0, jnp.int32),
                                                measurement, gait, command, with_mpc=with_mpc))
        if self.config.sim.gait != "trot":
            key = jax.random.key(0)
            self._replan(key, state, measurement, command, None, 0.0)
            if self.config.sim.realtime and self.config.sim.gait == "mcts":
                root = _on_planner_device(search.Root(
                    self._problem(state, measurement, command),
                    controller.phase_now(state, self.config.sim.timestep)))
                for share in (0.0, 1.0):         # both evaluators of a hybrid search compile
                    search.plan_with_budget(key, root, self.network_params,
                                            config=self.config.planner, setup=self.setup,
                                            evaluator=self.evaluator,
                                            late_evaluator=self.late_evaluator, budget=1e3,
                                            late_after=share)
        return time.perf_counter() - start


def run(config: RunConfig, log_dir: str, seed: int = 0,
        progress_bar: bool = False) -> tuple[LogReader, float]:
    """Builds, compiles and runs a simulation; returns the log and the compile seconds."""
    simulation = Simulation(config, seed)
    compile_seconds = simulation.warm_up()
    return simulation.run(log_dir, progress_bar=progress_bar), compile_seconds

