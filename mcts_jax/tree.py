"""The search tree: one dataclass of fixed-capacity arrays (mctx style).

Node 0 is the root (the robot's measured contact state). A node at depth d stands for the contact
sequence c_1 … c_d of its path, each contact held for one tree step; its contact state (flags and
timers) is the one reached after c_d. Nodes are appended in creation order; a node's children are
created together, when it is expanded.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mcts_jax.contact import NUM_CONTACTS, NUM_LEGS, ContactState


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tree:
    """A search tree of capacity C (all fields are arrays; add a leading axis to batch trees).

    Attributes:
      parent: [C] int32 parent index (NO_PARENT for the root and unused slots).
      action: [C] int32 index (into ``contact.CONTACTS``) of the node's own contact c_d.
      depth: [C] int32 number of tree steps from the root.
      sequence: [C, H] int32 contact indices c_1 … c_d of the path, UNSET beyond the depth.
      state: ContactState with fields [C, 4]: contact flags and timers after the node's step.
      visits: [C] int32 simulations in the node's subtree (its own included).
      cost_sum: [C] sum of the simulated node costs in the subtree.
      rollout_cost: [C] P̄_n, QP + swing-time cost of the node's rollouts: their mean, or their
        minimum (``PlannerConfig.rollout_statistic``) (NaN: none).
      value_cost: [C] value-function estimate of the node (NaN: none).
      node_cost: [C] the node's own simulated cost P_n (mix of the two above).
      completion: [C, H] int32 the node's cheapest rollout: a complete sequence through it.
      completion_cost: [C] that rollout's cost (QP + swing-time; inf: no rollout).
      children: [C, 16] int32 child index per next contact (UNVISITED if absent).
      expanded: [C] bool whether the node's children have been added.
      dead_end: [C] bool an expanded node without a feasible child.
      node_count: [] int32 number of used slots.
    """

    parent: jax.Array
    action: jax.Array
    depth: jax.Array
    sequence: jax.Array
    state: ContactState
    visits: jax.Array
    cost_sum: jax.Array
    rollout_cost: jax.Array
    value_cost: jax.Array
    node_cost: jax.Array
    completion: jax.Array
    completion_cost: jax.Array
    children: jax.Array
    expanded: jax.Array
    dead_end: jax.Array
    node_count: jax.Array

    ROOT_INDEX = 0
    NO_PARENT = -1
    UNVISITED = -1
    UNSET = -1

    @property
    def capacity(self) -> int:
        return self.parent.shape[-1]

    @property
    def depth_limit(self) -> int:
        return self.sequence.shape[-1]

    def mean_cost(self) -> jax.Array:
        """[C] visit-weighted mean cost of each node's subtree (inf where never simulated)."""
        return jnp.where(self.visits > 0, self.cost_sum / jnp.maximum(self.visits, 1), jnp.inf)


def init_tree(root: ContactState, capacity: int, depth_limit: int) -> Tree:
    """An empty tree holding only the root."""
    def full(shape, value, dtype):
        return jnp.full(shape, value, dtype)

    f32 = jnp.float32
    state = ContactState(
        full((capacity, NUM_LEGS), False, bool).at[0].set(root.contact),
        full((capacity, NUM_LEGS), 0.0, f32).at[0].set(root.swing_time),
        full((capacity, NUM_LEGS), 0.0, f32).at[0].set(root.stance_time))
    return Tree(
        parent=full((capacity,), Tree.NO_PARENT, jnp.int32),
        action=full((capacity,), Tree.UNSET, jnp.int32),
        depth=full((capacity,), 0, jnp.int32),
        sequence=full((capacity, depth_limit), Tree.UNSET, jnp.int32),
        state=state,
        visits=full((capacity,), 0, jnp.int32),
        cost_sum=full((capacity,), 0.0, f32),
        rollout_cost=full((capacity,), jnp.nan, f32),
        value_cost=full((capacity,), jnp.nan, f32),
        node_cost=full((capacity,), jnp.nan, f32),
        completion=full((capacity, depth_limit), Tree.UNSET, jnp.int32),
        completion_cost=full((capacity,), jnp.inf, f32),
        children=full((capacity, NUM_CONTACTS), Tree.UNVISITED, jnp.int32),
        expanded=full((capacity,), False, bool),
        dead_end=full((capacity,), False, bool),
        node_count=jnp.asarray(1, jnp.int32),
    )


def update(x: jax.Array, values: jax.Array, *indices: jax.Array) -> jax.Array:
    """x with x[indices] = values (scattered writes; out-of-range indices are dropped)."""
    return x.at[indices].set(values, mode="drop")
