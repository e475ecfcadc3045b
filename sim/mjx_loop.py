"""Many robots in MJX, in lockstep: one jitted function per planning round.

A round (``BatchSimulation.round``): measure every robot, plan for all of them at once
(``vmap`` of ``search.plan``; robots still settling keep standing), then the ``plan_every``
physics steps until the next plan, each with the leg controller and, every ``mpc_every`` steps,
the MPC, as a ``lax.scan`` of MJX steps. Robots that fell or finished their episode are reset in
place (a masked ``where``) with newly randomised parameters. No Python runs per robot or per
physics step.

Each physics step splits MuJoCo's step as the C loop's ``mj_step1``/``mj_step2`` do: position
and velocity stages, the measurement the controller reads (:func:`measure`), the controller,
then actuation, acceleration, the constraint solve and the integrator. The controller, the gait
sources and the scheduling (``sim.schedule``) are the C loop's functions; each robot's
randomised parameters (``sim.randomize``) give its command, swing gains and step height, pushes,
payload (in its MJX body mass and inertia, and in its MPC's and planner's rigid body).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco

with contextlib.redirect_stdout(io.StringIO()):    # mjx prints that the optional warp is absent
    from mujoco import mjx

from mcts_jax import contact, search, value
from mpc_jax import admm, condensed
from mpc_jax.mpc import MPC_SOLVER, MPCSetup
from mpc_jax.reference import Command
from sim import controller, randomize, robot, schedule
from sim.controller import ControllerConfig
from sim.terrain import Terrain, TerrainConfig


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """An episode of one robot in the MJX loop (the ``episode`` config section).

    Attributes:
      duration: episode length [s]; the robot is then reset with new parameters.
      timestep: physics step [s].
      mpc_every: physics steps between MPC solves.
      plan_every: physics steps between plans (a multiple of ``mpc_every``).
      settle_time: standing time at the start of an episode [s].
      fall_height: CoM height above the ground below which the robot has fallen [m].
      gait: 'mcts' (the planner) or 'trot'.
      trot_frequency, trot_duty: the periodic trot [Hz], [-].
    """

    duration: float = 8.0
    timestep: float = 0.001
    mpc_every: int = 4
    plan_every: int = 80
    settle_time: float = 0.5
    fall_height: float = 0.15
    gait: str = "mcts"
    trot_frequency: float = 2.0
    trot_duty: float = 0.6

    def __post_init__(self):
        if self.gait not in ("mcts", "trot"):
            raise ValueError(f"episode.gait must be 'mcts' or 'trot', got {self.gait!r}")
        if self.mpc_every < 1 or self.plan_every % self.mpc_every:
            raise ValueError(f"episode.plan_every ({self.plan_every}) must be a positive "
                             f"multiple of episode.mpc_every ({self.mpc_every})")
        if not self.timestep > 0 or not self.duration > self.settle_time >= 0:
            raise ValueError("episode: need timestep > 0 and duration > settle_time ≥ 0")


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """The MJX loop's settings (the sections of ``mcts-gait generate``'s config): as a run's
    (``sim.config.RunConfig``), with ``episode`` for ``sim`` and the ``randomize`` ranges for the
    fixed command and pushes. Defaults: the paper's planner (dt 0.08 s, M = 120, horizon 0.64 s;
    one rollout bucket of 16 children and one solve of 16·M, as batched planners should) and the
    control loop's MPC."""

    model: str = ""
    mpc: condensed.MPCConfig = condensed.MPCConfig()
    solver: admm.Settings = dataclasses.replace(MPC_SOLVER, max_iter=200)
    planner: search.PlannerConfig = search.PlannerConfig(child_buckets=(16,),
                                                         rollout_buckets=())
    controller: ControllerConfig = ControllerConfig()
    episode: EpisodeConfig = EpisodeConfig()
    randomize: randomize.RandomizeConfig = randomize.RandomizeConfig()
    terrain: TerrainConfig = TerrainConfig()

    def __post_init__(self):
        if self.episode.gait == "mcts":
            self.planner.check_mpc(self.mpc)
            if self.planner.rollouts == 0:
                raise ValueError("planner.rollouts = 0 means a value function alone: the "
                                 "dataset's targets need rollouts (planner.rollouts ≥ 1)")


class RobotState(NamedTuple):
    """One robot of the batch (every field gets a leading robot axis in a :class:`BatchState`).

    Attributes:
      data: its MJX data.
      body_mass, body_inertia: its model's body masses [nbody] and inertias [nbody, 3].
      params: its randomised parameters.
      control: the controller's state.
      timing: the push schedule.
      gait: the contact plan being executed.
      step: [] int32 physics steps since the episode started.
      episode: [] int32 episodes this robot has started.
      key: its PRNG key.
    """

    data: mjx.Data
    body_mass: jax.Array
    body_inertia: jax.Array
    params: randomize.RobotParameters
    control: controller.ControllerState
    timing: schedule.Schedule
    gait: controller.Gait
    step: jax.Array
    episode: jax.Array
    key: jax.Array


class RoundRecord(NamedTuple):
    """What one round leaves per robot (a leading robot axis). The tree fields are the
    dataset's (``train.dataset``); they are meaningful where ``planned``.

    Attributes:
      planned: [] bool a plan was made (walking, MCTS gait source, not failed).
      episode: [] int32 the robot's episode counter; time: [] episode time of the plan [s].
      params: [13] the robot's parameters (``randomize.PARAMETER_NAMES``).
      root_features: [30] the VF features shared by the tree's nodes.
      sequence: [C, H] int32 node paths; target: [C] P̄_n; visits: [C]; depth: [C];
        node_valid: [C] bool nodes with rollouts (the root and unused slots excluded).
      plan: [H] int32 the planned contact indices; status, expansions: [] int32.
      fell: [] bool the robot fell during the round; ended: [] bool its episode ended.
      mpc_cost: [] mean MPC tracking cost P̃ over the round's solves; pushes: [] pushes started.
    """

    planned: jax.Array
    episode: jax.Array
    time: jax.Array
    params: jax.Array
    root_features: jax.Array
    sequence: jax.Array
    target: jax.Array
    visits: jax.Array
    depth: jax.Array
    node_valid: jax.Array
    plan: jax.Array
    status: jax.Array
    expansions: jax.Array
    fell: jax.Array
    ended: jax.Array
    mpc_cost: jax.Array
    pushes: jax.Array


def physics_forward(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Position and velocity stages (``mj_step1``), with the subtree CoM velocities."""
    data = mjx.fwd_position(model, data)
    data = mjx.fwd_velocity(model, data)
    return mjx.subtree_vel(model, data)


def physics_advance(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Actuation, acceleration, constraint solve and integration (``mj_step2``)."""
    data = mjx.fwd_actuation(model, data)
    data = mjx.fwd_acceleration(model, data)
    data = mjx.solve(model, data)
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        return mjx.implicit(model, data)
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER:
        return mjx.euler(model, data)
    raise ValueError("the MJX loop supports the Euler and implicitfast integrators")


def measure(model: mjx.Model, data: mjx.Data, index: robot.RobotIndex,
            terrain: Terrain) -> controller.Measurement:
    """The controller's view of one robot's ``data`` (after :func:`physics_forward`); the same
    quantities as the C loop's ``Simulation.measure``."""
    base = index.base_body
    dof = int(model.jnt_dofadr[model.body_jntadr[base]])
    com = data.subtree_com[base]
    # MJX ≥ 3.3 keeps the JAX-backend-only fields in data._impl (direct access is deprecated).
    linear = getattr(data, "_impl", data).subtree_linvel[base]
    state = jnp.concatenate([com, linear,
                             robot.euler_angles(data.xquat[base], jnp),
                             data.qvel[dof + 3:dof + 6]])

    def foot(body, dofs):
        jacp, _ = mjx.jac(model, data, data.xpos[body], body)         # [nv, 3]
        return jacp.T[:, dofs], jacp.T @ data.qvel

    jacobians, velocities = jax.vmap(foot)(jnp.asarray(index.foot_bodies),
                                           jnp.asarray(index.dof_joints))
    return controller.Measurement(
        time=data.time.astype(jnp.float32), state=state.astype(jnp.float32),
        feet=data.xpos[index.foot_bodies].astype(jnp.float32),
        feet_velocity=velocities.astype(jnp.float32), jacobians=jacobians.astype(jnp.float32),
        bias=data.qfrc_bias[index.dof_joints].astype(jnp.float32),
        ground=terrain.height(com[0], com[1], jnp))


class BatchSimulation:
    """B robots in MJX (see the module doc) under ``config``; the MPC's nominal rigid body is
    computed from the model (``sim.robot.srb_params``), each robot's adds its payload."""

    def __init__(self, robots: int, config: BatchConfig):
        if robots < 1:
            raise ValueError(f"robots must be at least 1, got {robots}")
        self.robots, self.config = robots, config
        self.planner, self.episode = config.planner, config.episode
        self.controller_config, self.randomization = config.controller, config.randomize
        self.terrain = Terrain(config.terrain)
        self.model, self.index, params = robot.compile_world(config.model or None, self.terrain,
                                                             config.episode.timestep)
        self.setup = MPCSetup(robot=params, mpc=config.mpc, solver=config.solver)
        device = jax.local_devices()[0]     # (MJX's default is the first *global* device)
        self.mjx_model = mjx.put_model(self.model, device=device)
        data = mujoco.MjData(self.model)
        data.qpos[:] = robot.standing_qpos(self.model, self.index,
                                           self.terrain.height(0.0, 0.0))
        mujoco.mj_forward(self.model, data)
        self._initial_data = mjx.put_data(self.model, data, device=device)
        self._limits = jnp.asarray(self.index.torque_limits)
        self.round = jax.jit(self._round)

    # -- one robot ---------------------------------------------------------------------------

    def _robot_model(self, state: RobotState) -> mjx.Model:
        return self.mjx_model.tree_replace({"body_mass": state.body_mass,
                                            "body_inertia": state.body_inertia})

    def fresh_robot(self, key: jax.Array, episode: jax.Array) -> RobotState:
        """A robot at the start of an episode: standing, parameters drawn with ``key``."""
        sample_key, key = jax.random.split(key)
        params = randomize.sample(sample_key, self.randomization)
        mass, inertia = randomize.body_fields(params, jnp.asarray(self.mjx_model.body_mass),
                                              jnp.asarray(self.mjx_model.body_inertia),
                                              self.index.base_body)
        settle = schedule.steps(self.episode.settle_time, self.episode.timestep)
        stand = controller.make_gait(0.0, self.setup.mpc.dt, jnp.ones((1, 4), bool))
        return RobotState(
            data=self._initial_data, body_mass=mass, body_inertia=inertia, params=params,
            control=controller.init_state(self.setup),
            timing=schedule.init_schedule(settle, self._push(params)), gait=stand,
            step=jnp.zeros((), jnp.int32), episode=jnp.asarray(episode, jnp.int32), key=key)

    def _push(self, params: randomize.RobotParameters) -> schedule.Push:
        direction = jnp.stack([jnp.cos(params.push_direction), jnp.sin(params.push_direction),
                               jnp.zeros(())])
        return schedule.Push.create(params.push_force * direction, params.push_duration,
                                    params.push_interval, params.push_swing_phase,
                                    self.episode.timestep)

    def _command(self, params: randomize.RobotParameters, walking: jax.Array) -> Command:
        height = self.setup.robot.standing_height + params.height_offset
        walk = Command(jnp.stack([params.forward, params.lateral]), params.yaw_rate, height)
        stand = Command(jnp.zeros(2), jnp.zeros(()), height)
        return jax.tree.map(lambda a, b: jnp.where(walking, a, b), walk, stand)

    def _controller_config(self, params: randomize.RobotParameters) -> ControllerConfig:
        return dataclasses.replace(self.controller_config, step_height=params.step_height,
                                   swing_kp=params.swing_kp, swing_kd=params.swing_kd)

    def _physics_step(self, state: RobotState, carry, with_mpc: jax.Array):
        """One physics step of one robot; ``carry`` = (fell, cost sum, solves, pushes).
        ``with_mpc`` ([] bool, the same for every robot) runs the MPC in this step (a
        ``lax.cond``: the step is traced and compiled once, with and without it)."""
        episode, settle = self.episode, schedule.steps(self.episode.settle_time,
                                                         self.episode.timestep)
        model = self._robot_model(state)
        data = physics_forward(model, state.data)
        measurement = measure(model, data, self.index, self.terrain)
        walking = schedule.walking(state.step, settle)
        command = self._command(state.params, walking)
        gait = state.gait
        if episode.gait == "trot":
            trot = controller.trot(measurement.time, episode.trot_frequency, episode.trot_duty,
                                   self.setup.mpc.dt)
            gait = jax.tree.map(lambda a, b: jnp.where(walking & with_mpc, a, b), trot, gait)
        config = self._controller_config(state.params)
        control = controller.update_phase(state.control, gait, measurement, episode.timestep)

        def mpc(control):
            body = randomize.rigid_body(state.params, self.setup.robot)
            return controller.mpc_step(control, measurement, gait, command, self.setup, body)

        control = jax.lax.cond(with_mpc, mpc, lambda control: control, control)
        torques = controller.leg_torques(control, measurement, gait, command, self.setup,
                                         config, self._limits)
        push = self._push(state.params)
        timing, started, pushing = schedule.push_update(
            state.timing, state.step, walking,
            controller.swing_fraction(control, gait, measurement.time, config), push)
        ctrl = data.ctrl.at[self.index.actuators.reshape(-1)].set(torques.reshape(-1))
        force = data.xfrc_applied.at[self.index.base_body].set(0.0)
        force = force.at[self.index.base_body, 0:3].set(schedule.push_force(pushing, push))
        data = physics_advance(model, data.replace(ctrl=ctrl, xfrc_applied=force))
        fell, cost, solves, pushes = carry
        fell = fell | schedule.fallen(measurement, episode.fall_height)
        cost = cost + jnp.where(with_mpc, control.mpc_cost, 0.0)
        solves = solves + with_mpc.astype(jnp.int32)
        state = state._replace(data=data, control=control, timing=timing, gait=gait,
                               step=state.step + 1)
        return state, (fell, cost, solves, pushes + started.astype(jnp.int32))

    def _physics(self, state: RobotState):
        """The ``plan_every`` physics steps between two plans of one robot, the MPC in every
        ``mpc_every``-th (the first included)."""
        episode = self.episode

        def step(carry, index):
            return self._physics_step(*carry, with_mpc=index % episode.mpc_every == 0), None

        stats = (jnp.zeros((), bool), jnp.zeros(()), jnp.zeros((), jnp.int32),
                 jnp.zeros((), jnp.int32))
        (state, stats), _ = jax.lax.scan(step, (state, stats), jnp.arange(episode.plan_every))
        return state, stats

    def _plan(self, state: RobotState):
        """Plans from the robot's state now; returns (state with the new gait, record)."""
        settle = schedule.steps(self.episode.settle_time, self.episode.timestep)
        model = self._robot_model(state)
        data = physics_forward(model, state.data)
        measurement = measure(model, data, self.index, self.terrain)
        walking = schedule.walking(state.step, settle)
        command = self._command(state.params, walking)
        body = randomize.rigid_body(state.params, self.setup.robot)
        root = search.Root(controller.mpc_problem(state.control, measurement, command,
                                                  self.setup, body),
                           controller.phase_now(state.control, self.episode.timestep))
        key, sub = jax.random.split(state.key)
        result = search.plan(sub, root, config=self.planner, setup=self.setup)
        planned = walking & (result.status != search.Status.FAILED) & jnp.isfinite(result.cost)
        gait = controller.make_gait(measurement.time, self.planner.tree_dt, result.sequence)
        gait = jax.tree.map(lambda a, b: jnp.where(planned, a, b), gait, state.gait)
        tree = result.tree
        slots = jnp.arange(tree.capacity)
        record = dict(
            planned=planned, root_features=value.root_features(root.problem, root.timers),
            sequence=tree.sequence, target=tree.rollout_cost, visits=tree.visits,
            depth=tree.depth,
            node_valid=(slots > 0) & (slots < tree.node_count) & jnp.isfinite(tree.rollout_cost),
            plan=jax.vmap(contact.contact_index)(result.sequence), status=result.status,
            expansions=result.expansions)
        return state._replace(gait=gait, key=key), record

    def _robot_round(self, state: RobotState) -> tuple[RobotState, RoundRecord]:
        episode, time = state.episode, state.step * self.episode.timestep
        params = state.params.vector()
        if self.episode.gait == "mcts":
            state, record = self._plan(state)
        else:
            record = self._empty_record()
        state, (fell, cost, solves, pushes) = self._physics(state)
        ended = fell | (state.step >= round(self.episode.duration / self.episode.timestep))
        reset_key, key = jax.random.split(state.key)
        fresh = self.fresh_robot(reset_key, state.episode + 1)
        state = jax.tree.map(lambda a, b: jnp.where(ended, a, b), fresh,
                             state._replace(key=key))
        return state, RoundRecord(episode=episode, time=time.astype(jnp.float32), params=params,
                                  fell=fell, ended=ended,
                                  mpc_cost=cost / jnp.maximum(solves, 1), pushes=pushes,
                                  **record)

    def _empty_record(self) -> dict:
        capacity, depth = self.planner.capacity, self.planner.depth
        zeros = functools.partial(jnp.zeros, dtype=jnp.int32)
        return dict(planned=jnp.zeros((), bool),
                    root_features=jnp.zeros(value.ROOT_FEATURES, jnp.float32),
                    sequence=zeros((capacity, depth)), target=jnp.zeros(capacity, jnp.float32),
                    visits=zeros(capacity), depth=zeros(capacity),
                    node_valid=jnp.zeros(capacity, bool), plan=zeros(depth), status=zeros(()),
                    expansions=zeros(()))

    # -- the batch ---------------------------------------------------------------------------

    def init(self, key: jax.Array) -> RobotState:
        """The batch's first state: B robots with parameters drawn from ``key``."""
        keys = jax.random.split(key, self.robots)
        return jax.jit(jax.vmap(self.fresh_robot))(keys, jnp.zeros(self.robots, jnp.int32))

    def _round(self, state: RobotState) -> tuple[RobotState, RoundRecord]:
        return jax.vmap(self._robot_round)(state)
