"""When things happen in a run: walking, MPC ticks and plans, pushes, falls (pure JAX).

The one home of the scheduling logic of both loops: the C MuJoCo loop (one robot, ``sim.loop``)
and the MJX loop (many robots under ``vmap``, ``sim.mjx_loop``). Time is counted in physics steps
since the start of the run (or episode), as int32, so that both loops take the same decisions
without comparing accumulated floating-point clocks.

A run stands for ``settle`` steps, then walks. The MPC solves every ``mpc_every`` steps and the
planner replans every ``plan_every`` steps, counted from the start. Pushes: once ``interval``
steps have passed (after settling, then after the last push), the next push starts at the first
step at which a swinging foot *reaches* ``swing_phase`` of its swing (covered it now, had not at
the previous step: a foot already past that phase when the interval ends does not count, or a
gait that always has a foot in swing would be pushed at whatever phase that foot is in), and
lasts ``duration`` steps. A robot has fallen when its CoM is lower than ``fall_height`` above the
ground or its roll or pitch exceeds 1 rad (or its state is not finite).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sim.controller import Measurement

MAX_TILT = 1.0          # rad: |roll| or |pitch| beyond this is a fall


class Push(NamedTuple):
    """One robot's pushes (arrays; add a leading axis for many robots).

    Attributes:
      force: [3] world-frame force on the base while pushing [N] (zero: no pushes).
      duration: [] int32 length of a push [steps].
      interval: [] int32 steps from settling (then from a push's start) to the next push.
      swing_phase: [] fraction of its swing a foot must have covered for a push to start.
    """

    force: jax.Array
    duration: jax.Array
    interval: jax.Array
    swing_phase: jax.Array

    @classmethod
    def create(cls, force, duration: float, interval: float, swing_phase: float,
               timestep: float) -> Push:
        """From SI values: ``force`` [3] or a lateral force along +y [N], durations [s]."""
        force = jnp.asarray(force, jnp.float32)
        if force.ndim == 0:
            force = jnp.array([0.0, 1.0, 0.0], jnp.float32) * force
        return cls(force, steps(duration, timestep), steps(interval, timestep),
                   jnp.asarray(swing_phase, jnp.float32))


class Schedule(NamedTuple):
    """What the push logic carries between steps.

    Attributes:
      next_push: [] int32 first step at which the next push may start.
      push_end: [] int32 step at which the current (or last) push ends.
      swing_fraction: [4] each foot's swing fraction at the previous step (−1: stance).
    """

    next_push: jax.Array
    push_end: jax.Array
    swing_fraction: jax.Array


def steps(seconds, timestep: float) -> jax.Array:
    """Seconds → whole physics steps (int32, rounded)."""
    return jnp.round(jnp.asarray(seconds, jnp.float32) / timestep).astype(jnp.int32)


def init_schedule(settle: jax.Array, push: Push) -> Schedule:
    """The schedule of a run that starts now and settles for ``settle`` steps."""
    settle = jnp.asarray(settle, jnp.int32)
    return Schedule(settle + push.interval, jnp.zeros_like(settle),
                    jnp.full(settle.shape + (4,), -1.0, jnp.float32))


def walking(step, settle):
    """Whether the robot walks at ``step`` (it stands for the first ``settle`` steps)."""
    return step >= settle


def due(step, every):
    """Whether a periodic event (an MPC solve, a plan) falls on ``step``."""
    return step % every == 0


def push_update(schedule: Schedule, step: jax.Array, is_walking: jax.Array,
                swing_fraction: jax.Array, push: Push) -> tuple[Schedule, jax.Array, jax.Array]:
    """Advances the push logic by one step.

    Args:
      schedule: the carried push state.
      step: [] int32 the current step.
      is_walking: [] bool whether the robot walks now.
      swing_fraction: [4] fraction of its swing each foot has covered (negative in stance).
      push: the robot's pushes.

    Returns:
      (schedule, started [] bool: a push starts now, pushing [] bool: a push acts now).
    """
    enabled = jnp.any(push.force != 0)
    ready = enabled & is_walking & (step >= schedule.next_push) & (step >= schedule.push_end)
    reached = (swing_fraction >= push.swing_phase) & (schedule.swing_fraction < push.swing_phase)
    started = ready & jnp.any(reached)
    schedule = Schedule(jnp.where(started, step + push.interval, schedule.next_push),
                        jnp.where(started, step + push.duration, schedule.push_end),
                        swing_fraction.astype(jnp.float32))
    return schedule, started, step < schedule.push_end


def push_force(pushing: jax.Array, push: Push) -> jax.Array:
    """[3] the force on the base now [N]."""
    return jnp.where(pushing, push.force, 0.0)


def fallen(measurement: Measurement, fall_height: float) -> jax.Array:
    """[] bool: the robot has fallen (see the module doc; a non-finite state counts)."""
    clearance = measurement.state[2] - measurement.ground
    upright = jnp.all(jnp.abs(measurement.state[6:8]) <= MAX_TILT)
    return ~((clearance >= fall_height) & upright)
