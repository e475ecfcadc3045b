"""Reference trajectory of the base from a velocity command."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Command(NamedTuple):
    """A velocity command (a pytree of arrays, batchable).

    Attributes:
      velocity: [2] forward and lateral velocity in the heading (yaw) frame [m/s].
      yaw_rate: [] yaw rate [rad/s].
      height: [] CoM height above the ground [m].
    """

    velocity: jax.Array
    yaw_rate: jax.Array
    height: jax.Array

    @classmethod
    def create(cls, forward: float = 0.0, lateral: float = 0.0, yaw_rate: float = 0.0,
               height: float = 0.35, dtype=jnp.float32) -> Command:
        return cls(jnp.array([forward, lateral], dtype), jnp.asarray(yaw_rate, dtype),
                   jnp.asarray(height, dtype))


def heading_rotation(yaw: jax.Array) -> jax.Array:
    """[3, 3] rotation about z by ``yaw``."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                      jnp.stack([zero, zero, one])])


def reference_trajectory(state: jax.Array, command: Command, horizon: int,
                         dt: float) -> jax.Array:
    """Reference states at the MPC steps t_k = k·dt, k = 0..horizon.

    The base keeps the commanded height, zero roll and pitch, turns at the commanded yaw rate
    from the current yaw, and moves with the commanded velocity rotated by the reference yaw;
    the horizontal position integrates that velocity from the current position.

    Args:
      state: [12] current SRB state (see ``mpc_jax.srb``).
      command: the velocity command.
      horizon: number of MPC steps N.
      dt: MPC step [s].

    Returns:
      [N + 1, 12] reference states.
    """
    dtype = state.dtype
    steps = jnp.arange(horizon + 1, dtype=dtype)
    yaw = state[8] + command.yaw_rate * dt * steps
    planar = jnp.concatenate([command.velocity.astype(dtype), jnp.zeros(1, dtype)])
    velocity = jax.vmap(lambda y: heading_rotation(y) @ planar)(yaw)
    displacement = jnp.concatenate([jnp.zeros((1, 3), dtype),
                                    jnp.cumsum(velocity[:-1] * dt, axis=0)])
    position = state[None, 0:3] + displacement
    position = position.at[:, 2].set(command.height)
    zeros = jnp.zeros_like(yaw)
    euler = jnp.stack([zeros, zeros, yaw], axis=1)
    omega = jnp.stack([zeros, zeros, jnp.broadcast_to(command.yaw_rate, yaw.shape)], axis=1)
    return jnp.concatenate([position, velocity, euler, omega], axis=1).astype(dtype)
