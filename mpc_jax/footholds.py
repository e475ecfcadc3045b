"""Footholds (Raibert heuristic + capture point) and the feet positions along a contact schedule.

A foot that touches down at time t lands at its foothold

    p = hip(t) + (T_stance / 2) v_ref + k √(h/g) (v − v_ref),        (clipped, on the ground)

where hip(t) is the point under the leg (hip + lateral thigh offset) at the reference pose at t,
yaw-aligned and projected on the ground. The same function places the feet predicted by the MPC
and the swing targets of the leg controller, so the two agree.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mpc_jax.reference import heading_rotation
from mpc_jax.robot import RobotParams


@dataclasses.dataclass(frozen=True)
class FootholdConfig:
    """Foothold heuristic.

    Attributes:
      stance_time: nominal stance duration T_stance of the Raibert term [s].
      capture_gain: gain k of the capture-point term.
      max_offset: bound on each horizontal component of the capture-point term [m].
    """

    stance_time: float = 0.3
    capture_gain: float = 1.0
    max_offset: float = 0.1


def nominal_feet(reference_state: jax.Array, robot: RobotParams,
                 ground_height: jax.Array | float = 0.0) -> jax.Array:
    """[4, 3] points under each leg on the ground, for a [12] base state (yaw only)."""
    offsets = robot.nominal_feet.astype(reference_state.dtype)
    rotated = offsets @ heading_rotation(reference_state[8]).T
    feet = reference_state[None, 0:3] + rotated
    return feet.at[:, 2].set(ground_height)


def foothold(reference_state: jax.Array, velocity: jax.Array, robot: RobotParams,
             config: FootholdConfig, ground_height: jax.Array | float = 0.0) -> jax.Array:
    """[4, 3] footholds for feet touching down at a reference pose.

    Args:
      reference_state: [12] reference base state at touchdown.
      velocity: [3] measured CoM velocity (world) for the capture-point term.
      robot: robot parameters.
      config: heuristic settings.
      ground_height: terrain height under the feet [m].
    """
    v_ref = reference_state[3:6]
    height = jnp.maximum(reference_state[2] - ground_height, 1e-3)
    raibert = 0.5 * config.stance_time * v_ref
    capture = config.capture_gain * jnp.sqrt(height / robot.gravity) * (velocity - v_ref)
    capture = jnp.clip(capture, -config.max_offset, config.max_offset)
    step = (raibert + capture).at[2].set(0.0)
    return nominal_feet(reference_state, robot, ground_height) + step[None, :]


def foot_positions(schedule: jax.Array, contact: jax.Array, feet: jax.Array, state: jax.Array,
                   reference: jax.Array, robot: RobotParams, config: FootholdConfig,
                   ground_height: jax.Array | float = 0.0) -> jax.Array:
    """Where each foot is at each MPC step of a contact schedule.

    A foot in stance now stays where it is until it lifts off; a foot that touches down at step k
    (stance at k, swing at k − 1, or swing now for k = 0) moves to its foothold at the reference
    pose of step k. During swing the position is the next foothold (it carries no force).

    Args:
      schedule: [N, 4] bool, True = stance during step k.
      contact: [4] bool current contact state.
      feet: [4, 3] current foot positions (world).
      state: [12] current SRB state (its velocity enters the capture-point term).
      reference: [N + 1, 12] reference states.
      robot, config, ground_height: see :func:`foothold`.

    Returns:
      [N, 4, 3] foot positions.
    """
    horizon = schedule.shape[0]
    targets = jax.vmap(lambda r: foothold(r, state[3:6], robot, config, ground_height))(
        reference[:horizon])
    previous = jnp.concatenate([contact[None], schedule[:-1]], axis=0).astype(bool)
    stance = schedule.astype(bool)
    touchdown = stance & ~previous
    # Index of the latest touchdown at or before each step (-1: none yet).
    steps = jnp.arange(horizon)[:, None]
    # (Running extrema by associative scans: log2 N elementwise levels, where cummax and cummin
    # lower to a reduce-window of N² work.)
    last = jax.lax.associative_scan(jnp.maximum, jnp.where(touchdown, steps, -1), axis=0)
    # The next touchdown at or after each step, for swing steps (horizon: none in the horizon).
    nxt = jax.lax.associative_scan(jnp.minimum, jnp.where(touchdown, steps, horizon), axis=0,
                                   reverse=True)
    in_first_stance = stance & (last < 0)
    swing_target = jnp.clip(nxt, 0, horizon - 1)
    index = jnp.where(stance, jnp.maximum(last, 0), swing_target)
    landed = jnp.take_along_axis(targets, index[:, :, None], axis=0)
    return jnp.where(in_first_stance[:, :, None], feet[None], landed)
