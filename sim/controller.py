"""The locomotion controller, in pure JAX (jittable, ``vmap``-able over robots).

Three clocks (paper Fig. 1): the gait source gives a contact plan (a trot, or the MCTS planner at
12.5 Hz); the MPC solves the condensed QP of the plan's schedule at about 250 Hz, warm-started;
the leg controller runs every simulation step: stance legs apply τ = −Jᵀf with the MPC's forces,
swing legs track a smooth swing trajectory to their foothold with task-space PD plus the joints'
bias torques as feed-forward; torques are clipped to the motors' limits.

The simulator hands the controller a :class:`Measurement` (arrays only), so the same functions run
one robot under C MuJoCo and many under MJX.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcts_jax.contact import ContactState, advance
from mpc_jax import admm, condensed, footholds, reference, srb
from mpc_jax.mpc import MPCSetup, solve_mpc


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Leg controller settings (the ``controller`` config section).

    Attributes:
      step_height: apex of the swing trajectory above its end points [m].
      swing_kp: task-space stiffness of swing feet [N/m].
      swing_kd: task-space damping of swing feet [N s/m].
      nominal_swing_time: swing duration assumed when the plan has no touchdown ahead [s].
      foot_radius: height of a foot's centre above the ground in contact [m].
    """

    step_height: float = 0.07
    swing_kp: float = 900.0
    swing_kd: float = 30.0
    nominal_swing_time: float = 0.3
    foot_radius: float = 0.0265


GAIT_LENGTH = 32           # entries of every Gait (one compiled controller for every source)


class Gait(NamedTuple):
    """A contact plan: contacts[k] holds over [start + k·step, start + (k+1)·step); the last one
    continues afterwards. Produced by a trot or by the planner (see :func:`make_gait`).

    Attributes:
      start: [] time of the first entry [s].
      step: [] duration of an entry [s].
      contacts: [K, 4] bool, True = stance.
    """

    start: jax.Array
    step: jax.Array
    contacts: jax.Array


class Measurement(NamedTuple):
    """What the controller reads from the robot at one instant (world frame, SI units).

    Attributes:
      time: [] simulation time [s].
      state: [12] SRB state (CoM position and velocity, ZYX Euler angles, base angular rate).
      feet: [4, 3] foot centres; feet_velocity: [4, 3].
      jacobians: [4, 3, 3] translational Jacobian of each foot w.r.t. its leg's joints.
      bias: [4, 3] joint bias torques (gravity, Coriolis) of each leg [N m].
      ground: [] ground height under the robot [m].
    """

    time: jax.Array
    state: jax.Array
    feet: jax.Array
    feet_velocity: jax.Array
    jacobians: jax.Array
    bias: jax.Array
    ground: jax.Array


class ControllerState(NamedTuple):
    """What the controller carries between steps (a pytree).

    Attributes:
      phase: executed contact (stance/swing) and the time spent in the current phase per leg.
      liftoff: [4, 3] where each swing foot left the ground; liftoff_time: [4] when.
      forces: [4, 3] the ground reaction forces of the last MPC solve [N].
      warm_x, warm_y: the last MPC solution (warm start).
      mpc_cost: [] the tracking cost P̃ of the last MPC solve.
      mpc_status: [] its solver status.
    """

    phase: ContactState
    liftoff: jax.Array
    liftoff_time: jax.Array
    forces: jax.Array
    warm_x: jax.Array
    warm_y: jax.Array
    mpc_cost: jax.Array
    mpc_status: jax.Array


def make_gait(start, step, contacts) -> Gait:
    """A Gait of GAIT_LENGTH entries from contacts [K, 4] (the last entry repeated)."""
    contacts = jnp.asarray(contacts, bool)
    index = jnp.minimum(jnp.arange(GAIT_LENGTH), contacts.shape[0] - 1)
    return Gait(jnp.asarray(start, jnp.float32), jnp.asarray(step, jnp.float32), contacts[index])


def gait_contact(gait: Gait, time: jax.Array) -> jax.Array:
    """[4] bool: the gait's contact at ``time``."""
    index = jnp.floor((time - gait.start) / gait.step + 1e-6).astype(jnp.int32)
    return gait.contacts[jnp.clip(index, 0, gait.contacts.shape[0] - 1)]


def trot(time: jax.Array, frequency: float, duty: float, step: float) -> Gait:
    """A periodic trot from ``time``: diagonal pairs (FL, RR) and (FR, RL) half a cycle apart,
    each foot in stance for ``duty`` of the cycle; entries of ``step`` seconds."""
    time = jnp.asarray(time, jnp.float32)
    offsets = jnp.array([0.0, 0.5, 0.5, 0.0], jnp.float32)
    times = time + step * (jnp.arange(GAIT_LENGTH, dtype=jnp.float32) + 0.5)
    phase = jnp.mod(times[:, None] * frequency + offsets[None, :], 1.0)
    return make_gait(time, step, phase < duty)


def init_state(setup: MPCSetup, contact: jax.Array | None = None) -> ControllerState:
    """A controller at rest: every foot in stance (or ``contact``), timers at zero."""
    n = setup.mpc.horizon * 12
    m = setup.mpc.horizon * 20
    contact = jnp.ones(4, bool) if contact is None else jnp.asarray(contact, bool)
    weight = setup.robot.mass * setup.robot.gravity / 4
    return ControllerState(
        phase=ContactState.create(contact), liftoff=jnp.zeros((4, 3)),
        liftoff_time=jnp.zeros(4), forces=jnp.tile(jnp.array([0.0, 0.0, weight]), (4, 1)),
        warm_x=jnp.zeros(n), warm_y=jnp.zeros(m), mpc_cost=jnp.zeros(()),
        mpc_status=jnp.zeros((), jnp.int32))


def phase_now(state: ControllerState, dt: float) -> ContactState:
    """The executed contact state at the start of this physics step, the planner's root timers.

    ``state.phase`` was last advanced at the previous step (``update_phase`` runs after the plan
    in both loops), so each leg's current phase has lasted ``dt`` [s] longer than it says. With
    the stale timers a swing that began on a tree step reads 0.239 s at 0.24 s and may not touch
    down before the next tree step: every swing and stance of the closed loop came out one tree
    step longer than the timing rules ask (0.32 s swings, never the 0.24 s minimum).
    """
    return advance(state.phase, state.phase.contact, dt)


def update_phase(state: ControllerState, gait: Gait, measurement: Measurement,
                 dt: float) -> ControllerState:
    """Advances each leg's phase to the gait's contact now; records liftoffs."""
    wanted = gait_contact(gait, measurement.time)
    same = wanted == state.phase.contact
    lifting = state.phase.contact & ~wanted
    swing = jnp.where(wanted, 0.0, jnp.where(same, state.phase.swing_time + dt, 0.0))
    stance = jnp.where(wanted, jnp.where(same, state.phase.stance_time + dt, 0.0), 0.0)
    return state._replace(
        phase=ContactState(wanted, swing, stance),
        liftoff=jnp.where(lifting[:, None], measurement.feet, state.liftoff),
        liftoff_time=jnp.where(lifting, measurement.time, state.liftoff_time))


def mpc_schedule(gait: Gait, time: jax.Array, setup: MPCSetup) -> jax.Array:
    """[N, 4] the gait's contacts over the MPC horizon from ``time``."""
    steps = time + setup.mpc.dt * (jnp.arange(setup.mpc.horizon) + 0.5)
    return jax.vmap(lambda t: gait_contact(gait, t))(steps)


def mpc_problem(state: ControllerState, measurement: Measurement, command: reference.Command,
                setup: MPCSetup, body: srb.RigidBody | None = None) -> condensed.Problem:
    """The MPC problem of now: reference from the command (height over the ground); ``body``
    overrides the setup's mass properties (see ``condensed.Problem``)."""
    ref = _reference(measurement, command, setup.mpc.horizon, setup.mpc.dt)
    return condensed.Problem(measurement.state, ref, state.phase.contact, measurement.feet, body)


def _reference(measurement: Measurement, command: reference.Command, horizon: int,
               dt: float) -> jax.Array:
    """[horizon, 12] the command's reference, its height taken over the ground under the robot."""
    command = command._replace(height=command.height + measurement.ground)
    return reference.reference_trajectory(measurement.state, command, horizon, dt)


def mpc_step(state: ControllerState, measurement: Measurement, gait: Gait,
             command: reference.Command, setup: MPCSetup,
             body: srb.RigidBody | None = None) -> ControllerState:
    """Solves the MPC of the gait's schedule, warm-started; keeps the first forces."""
    problem = mpc_problem(state, measurement, command, setup, body)
    schedule = mpc_schedule(gait, measurement.time, setup)
    warm = admm.Solution(state.warm_x, state.warm_y, None, None, None, None, None, None)
    result = solve_mpc(problem, schedule, setup, warm, measurement.ground)
    forces = jnp.where(jnp.isfinite(result.forces), result.forces, state.forces)
    return state._replace(forces=forces, warm_x=result.solution.x, warm_y=result.solution.y,
                          mpc_cost=result.cost, mpc_status=result.solution.status)


def touchdown_time(gait: Gait, time: jax.Array, state: ControllerState,
                   config: ControllerConfig) -> jax.Array:
    """[4] when each swing foot is planned to land: the gait's next stance entry ahead."""
    k = jnp.arange(gait.contacts.shape[0])
    starts = gait.start + gait.step * k
    ahead = (starts[:, None] > time) & gait.contacts
    first = jnp.argmax(ahead, axis=0)
    found = jnp.any(ahead, axis=0)
    nominal = state.liftoff_time + config.nominal_swing_time
    return jnp.where(found, starts[first], jnp.maximum(nominal, time + gait.step))


def swing_progress(gait: Gait, time: jax.Array, state: ControllerState,
                   config: ControllerConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per leg [4]: the fraction of its swing covered at ``time`` (from liftoff to the planned
    touchdown), the swing's duration [s] and the touchdown time [s]. Meaningful for swing legs."""
    landing = touchdown_time(gait, time, state, config)
    duration = jnp.maximum(landing - state.liftoff_time, gait.step)
    return (time - state.liftoff_time) / duration, duration, landing


def swing_fraction(state: ControllerState, gait: Gait, time: jax.Array,
                   config: ControllerConfig) -> jax.Array:
    """[4] fraction of its swing each swing foot has covered at ``time``; −1 for stance feet."""
    fraction = swing_progress(gait, time, state, config)[0]
    return jnp.where(state.phase.contact, -1.0, fraction)


def swing_trajectory(start: jax.Array, end: jax.Array, progress: jax.Array, duration: jax.Array,
                     height: float) -> tuple[jax.Array, jax.Array]:
    """Position and velocity [3] along a smooth swing from ``start`` to ``end`` [3].

    Horizontal: smoothstep 3s² − 2s³; vertical: the same blend of the end heights plus a bump
    16·h·s²(1 − s)² peaking at ``height`` mid-swing; zero velocity at both ends. ``progress`` s
    is in [0, 1], ``duration`` [s] scales the velocity.
    """
    s = jnp.clip(progress, 0.0, 1.0)
    blend = 3 * s**2 - 2 * s**3
    dblend = 6 * s * (1 - s)
    bump = 16 * height * s**2 * (1 - s) ** 2
    dbump = 32 * height * s * (1 - s) * (1 - 2 * s)
    position = start + (end - start) * blend
    position = position.at[2].add(bump)
    velocity = ((end - start) * dblend).at[2].add(dbump) / jnp.maximum(duration, 1e-3)
    return position, velocity


def leg_torques(state: ControllerState, measurement: Measurement, gait: Gait,
                command: reference.Command, setup: MPCSetup, config: ControllerConfig,
                torque_limits: jax.Array) -> jax.Array:
    """[4, 3] joint torques: −Jᵀf for stance legs, swing PD + bias for swing legs, clipped."""
    stance = state.phase.contact
    stance_torque = -jnp.einsum("lij,li->lj", measurement.jacobians, state.forces)
    progress, duration, landing = swing_progress(gait, measurement.time, state, config)
    # Footholds for the predicted touchdown: the reference pose at that time.
    now = _reference(measurement, command, 1, 1.0)[0]

    def target(lead_time):
        ahead = now.at[0:3].add(now[3:6] * lead_time)
        ahead = ahead.at[8].add(command.yaw_rate * lead_time)
        return footholds.foothold(ahead, measurement.state[3:6], setup.robot,
                                  setup.mpc.foothold, measurement.ground)

    lead = jnp.maximum(landing - measurement.time, 0.0)
    targets = jax.vmap(target)(lead)[jnp.arange(4), jnp.arange(4)]             # [4, 3]
    targets = targets.at[:, 2].set(measurement.ground + config.foot_radius)
    desired, desired_velocity = jax.vmap(
        lambda a, b, s, d: swing_trajectory(a, b, s, d, config.step_height))(
        state.liftoff, targets, progress, duration)
    task_force = (config.swing_kp * (desired - measurement.feet)
                  + config.swing_kd * (desired_velocity - measurement.feet_velocity))
    swing_torque = jnp.einsum("lij,li->lj", measurement.jacobians, task_force) + measurement.bias
    torques = jnp.where(stance[:, None], stance_torque, swing_torque)
    return jnp.clip(torques, -torque_limits, torque_limits)
