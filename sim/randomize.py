"""Per-robot domain randomisation for dataset generation (the paper's Sec. III-A list).

``sample(key, config)`` is one pure function from a PRNG key to a robot's parameters, uniform in
the configured ranges (a range (a, a) fixes the value); ``jax.vmap`` it over keys for many
robots. ``apply`` puts a robot's payload into its MJX model fields and its single-rigid-body mass
properties (what its MPC and planner use).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpc_jax import srb
from mpc_jax.robot import RobotParams


@dataclasses.dataclass(frozen=True)
class RandomizeConfig:
    """Uniform ranges (low, high) of each robot's parameters (the ``randomize`` section).

    Attributes:
      forward, lateral: velocity command in the heading frame [m/s].
      yaw_rate: yaw-rate command [rad/s].
      step_height: swing apex height [m].
      payload: mass added to the base (inertia scaled with it) [kg].
      swing_kp, swing_kd: task-space swing gains [N/m], [N s/m].
      height_offset: commanded CoM height minus the nominal standing height [m].
      push_force: push magnitude [N] (horizontal, direction uniform in [0, 2π)).
      push_duration: push duration [s].
      push_interval: time between pushes [s].
      push_swing_phase: swing fraction at which a push starts.
    """

    forward: tuple[float, float] = (0.0, 0.5)
    lateral: tuple[float, float] = (-0.15, 0.15)
    yaw_rate: tuple[float, float] = (-0.3, 0.3)
    step_height: tuple[float, float] = (0.05, 0.1)
    payload: tuple[float, float] = (0.0, 4.0)
    swing_kp: tuple[float, float] = (700.0, 1100.0)
    swing_kd: tuple[float, float] = (20.0, 40.0)
    height_offset: tuple[float, float] = (-0.03, 0.02)
    push_force: tuple[float, float] = (0.0, 150.0)
    push_duration: tuple[float, float] = (0.05, 0.15)
    push_interval: tuple[float, float] = (1.5, 4.0)
    push_swing_phase: tuple[float, float] = (0.0, 0.8)

    def __post_init__(self):
        for field in dataclasses.fields(self):
            low, high = getattr(self, field.name)
            if not low <= high:
                raise ValueError(f"randomize.{field.name}: the range must be (low, high) with "
                                 f"low ≤ high, got ({low}, {high})")
        positive = ("push_duration", "push_interval", "swing_kp", "step_height")
        for name in positive:
            if not getattr(self, name)[0] > 0:
                raise ValueError(f"randomize.{name} must stay positive, got {getattr(self, name)}")
        if self.push_duration[1] >= self.push_interval[0]:
            raise ValueError("randomize.push_duration must stay below randomize.push_interval")
        if self.payload[0] < 0 or self.push_force[0] < 0 or self.swing_kd[0] < 0:
            raise ValueError("randomize.payload, push_force and swing_kd must be non-negative")
        if not (0.0 <= self.push_swing_phase[0] and self.push_swing_phase[1] < 1.0):
            raise ValueError("randomize.push_swing_phase must lie in [0, 1)")


class RobotParameters(NamedTuple):
    """One robot's randomised parameters (arrays [] unless stated; a leading axis for many).

    The fields follow :class:`RandomizeConfig`; ``push_direction`` [rad] is the push's heading
    in the world's horizontal plane.
    """

    forward: jax.Array
    lateral: jax.Array
    yaw_rate: jax.Array
    step_height: jax.Array
    payload: jax.Array
    swing_kp: jax.Array
    swing_kd: jax.Array
    height_offset: jax.Array
    push_force: jax.Array
    push_duration: jax.Array
    push_interval: jax.Array
    push_swing_phase: jax.Array
    push_direction: jax.Array

    def vector(self) -> jax.Array:
        """[..., 13] the parameters side by side (the dataset's ``params``, in field order)."""
        return jnp.stack(list(self), axis=-1)


PARAMETER_NAMES = RobotParameters._fields


def sample(key: jax.Array, config: RandomizeConfig) -> RobotParameters:
    """A robot's parameters, uniform in the ranges of ``config`` (pure; vmap over keys)."""
    names = [f.name for f in dataclasses.fields(config)]
    keys = jax.random.split(key, len(names) + 1)
    values = {name: jax.random.uniform(k, (), jnp.float32, *getattr(config, name))
              for name, k in zip(names, keys[:-1], strict=True)}
    direction = jax.random.uniform(keys[-1], (), jnp.float32, 0.0, 2 * jnp.pi)
    return RobotParameters(**values, push_direction=direction)


def rigid_body(params: RobotParameters, robot: RobotParams) -> srb.RigidBody:
    """The SRB mass properties of a robot carrying its payload at the base: mass m + Δm and the
    composite inertia scaled by (m + Δm)/m (the payload spread like the robot's own mass)."""
    body = srb.RigidBody.from_robot(robot)
    scale = (robot.mass + params.payload) / robot.mass
    return body._replace(mass=body.mass * scale, inertia=body.inertia * scale)


def body_fields(params: RobotParameters, body_mass: jax.Array, body_inertia: jax.Array,
                base: int) -> tuple[jax.Array, jax.Array]:
    """(body_mass [nbody], body_inertia [nbody, 3]) of the MJX model with the payload on the base
    body (its diagonal inertia scaled with its mass)."""
    scale = (body_mass[base] + params.payload) / body_mass[base]
    return (body_mass.at[base].multiply(scale), body_inertia.at[base].multiply(scale))
