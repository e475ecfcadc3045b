"""Value-function input features of tree nodes and the hybrid node cost (paper Sec. IV).

Features of a node n (the paper's VF input, Sec. IV-B), 30 + 4H values:
[z error (1), velocity error (3), orientation error (3), angular-rate error (3), feet w.r.t. the
CoM (12), swing times (4), stance times (4), contact sequence to n (4·H, −1 padded)].
Errors are measured − reference at the root; vectors are expressed in the heading (yaw) frame, so
a value function does not depend on where the robot faces.

The node cost mixes the rollouts and the value function, P_n = α·P̄_n + (1 − α)·P̄_vf; without
rollouts (M = 0) it is P̄_vf alone, without a value function P̄_n alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from mcts_jax.contact import CONTACTS, NUM_LEGS, ContactState
from mpc_jax.condensed import Problem
from mpc_jax.reference import heading_rotation

ROOT_FEATURES = 30
# A value function maps (params, features [K, F]) to costs [K].
ValueFunction = Callable[[Any, jax.Array], jax.Array]


def feature_size(depth_limit: int) -> int:
    """30 + 4H."""
    return ROOT_FEATURES + NUM_LEGS * depth_limit


def root_features(problem: Problem, timers: ContactState) -> jax.Array:
    """[30] the features shared by every node of a plan (state errors, feet, timers)."""
    state, reference = problem.state, problem.reference[0]
    to_heading = heading_rotation(reference[8]).T
    error = state - reference
    yaw_error = jnp.arctan2(jnp.sin(error[8]), jnp.cos(error[8]))
    feet = (problem.feet - state[None, 0:3]) @ to_heading.T
    return jnp.concatenate([
        error[2:3], to_heading @ error[3:6], jnp.stack([error[6], error[7], yaw_error]),
        error[9:12], feet.reshape(-1), timers.swing_time, timers.stance_time,
    ]).astype(jnp.float32)


def node_features(root: jax.Array, sequences: jax.Array) -> jax.Array:
    """[..., 30 + 4H] features of nodes from the root features [30] and their sequences [..., H]
    (contact indices, −1 beyond the node's depth)."""
    contacts = jnp.asarray(CONTACTS, jnp.float32)[jnp.maximum(sequences, 0)]   # [..., H, 4]
    contacts = jnp.where((sequences >= 0)[..., None], contacts, -1.0)
    flat = contacts.reshape(sequences.shape[:-1] + (-1,))
    return jnp.concatenate([jnp.broadcast_to(root, flat.shape[:-1] + root.shape), flat], axis=-1)


def mix(rollout_cost: jax.Array | None, value_cost: jax.Array | None,
        alpha: float) -> jax.Array:
    """P_n = α·P̄_n + (1 − α)·P̄_vf, or whichever of the two exists."""
    if value_cost is None:
        return rollout_cost
    if rollout_cost is None:
        return value_cost
    return alpha * rollout_cost + (1.0 - alpha) * value_cost
