"""Simulation: random completions of a node's sequence scored by batched MPC QPs (Eq. 3).

A rollout of node n completes n's contact sequence to the horizon with contacts drawn uniformly
among the feasible ones, and costs the MPC tracking cost P̃ of that schedule (the condensed QP,
solved) plus the swing-time cost. All rollouts of one expansion are one batched QP solve, sharing
P and A (``mpc_jax.condensed.build_shared_qps``) or each with its own exact QP
(``mpc_jax.condensed.build_exact_qps``).

Swing-time cost. The paper's term λ Σ_l (T_sw_r − T_sw,l) drives each
leg's swing time towards a reference; it is implemented as λ·|T_sw − T_sw_r| for every swing phase
that ends (touchdown) inside the rollout, its duration counted from the swing's start (before the
root for a leg already in swing), plus λ·max(0, T_sw − T_sw_r) for a swing still open at the
horizon (its overrun is certain).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcts_jax import contact
from mpc_jax import admm, condensed
from mpc_jax.mpc import MPCSetup


class RolloutCosts(NamedTuple):
    """Costs of a batch of rollouts, each [B].

    Attributes:
      total: P̃ + swing-time cost (the summand of Eq. 3).
      tracking: P̃, the MPC tracking cost of the rollout's schedule.
      swing: the swing-time cost.
      status: the QP solver's status (``mpc_jax.admm.Status``).
    """

    total: jax.Array
    tracking: jax.Array
    swing: jax.Array
    status: jax.Array


def swing_time_cost(sequence: jax.Array, root: contact.ContactState, tree_dt: float,
                    weight: float, reference_swing_time: float) -> jax.Array:
    """The swing-time cost of one complete sequence [H] of contact indices (see module doc)."""
    contacts = jnp.asarray(contact.CONTACTS)[sequence]                     # [H, 4]

    def step(carry, stance):
        swing, cost = carry
        touchdown = (swing > 0) & stance
        cost += jnp.sum(jnp.where(touchdown, jnp.abs(swing - reference_swing_time), 0.0))
        swing = jnp.where(stance, 0.0, swing + tree_dt)
        return (swing, cost), None

    swing0 = jnp.where(root.contact, 0.0, root.swing_time).astype(jnp.float32)
    (swing, cost), _ = jax.lax.scan(step, (swing0, jnp.zeros((), jnp.float32)), contacts)
    overrun = jnp.sum(jnp.maximum(swing - reference_swing_time, 0.0) * (swing > 0))
    return weight * (cost + overrun)


def complete(key: jax.Array, paths: jax.Array, depths: jax.Array, actions: jax.Array,
             states: contact.ContactState, rollouts: int, tree_dt: float,
             rules: contact.TimingRules, max_swing_legs: int = contact.NUM_LEGS) -> jax.Array:
    """Random completions of the sequences path + action of each candidate child.

    Args:
      key: PRNG key.
      paths: [K, H] contact indices of each child's parent path (first ``depth`` valid).
      depths: [K] the parents' depths d.
      actions: [K] the children's contacts (indices).
      states: ContactState [K, 4] of the children (after their contact).
      rollouts: M completions per child.
      tree_dt: tree step [s]; rules: timing rules.

    Returns:
      [K, M, H] int32 complete sequences (path, then the child's contact at d, then random).
    """
    horizon = paths.shape[-1]
    steps = jnp.arange(horizon)

    def one(key, path, depth, action, state):
        tail = contact.random_completion(key, state, horizon, tree_dt, rules,
                                         max_swing_legs)                     # [H, 4]
        tail = contact.contact_index(tail)
        shifted = tail[jnp.clip(steps - depth - 1, 0, horizon - 1)]
        return jnp.where(steps < depth, path, jnp.where(steps == depth, action, shifted))

    keys = jax.random.split(key, (actions.shape[0], rollouts))
    per_child = jax.vmap(one, in_axes=(0, None, None, None, None))       # over the M rollouts
    return jax.vmap(per_child)(keys, paths, depths, actions, states)


class Distinct(NamedTuple):
    """The distinct rows of a batch of sequences (see :func:`distinct`); R rows in all.

    Attributes:
      first: [R] int32 a row holding each distinct sequence, in the order of their ids (the
        first ``count`` entries; the rest are row 0, as padding).
      index: [R] int32 the id of each valid row's sequence (a valid row's sequence is
        ``sequences[first[index]]``; invalid rows: any id below ``count``).
      weight: [R] float32 how many valid rows hold each distinct sequence (0 beyond ``count``).
      count: [] int32 number of distinct sequences among the valid rows.
    """

    first: jax.Array
    index: jax.Array
    weight: jax.Array
    count: jax.Array


def _sort_keys(sequences: jax.Array) -> list[jax.Array]:
    """The columns of ``sequences`` [R, H] (contact indices, each below ``NUM_CONTACTS``)
    packed into uint32 keys [R], eight columns of 4 bits a key, the first columns the most
    significant: the keys in order sort the rows lexicographically (one key up to H = 8)."""
    bits = (contact.NUM_CONTACTS - 1).bit_length()
    per_key = 32 // bits
    keys = []
    for start in range(0, sequences.shape[1], per_key):
        chunk = sequences[:, start:start + per_key].astype(jnp.uint32)
        shifts = bits * jnp.arange(chunk.shape[1] - 1, -1, -1, dtype=jnp.uint32)
        keys.append(jnp.sum(jnp.left_shift(chunk, shifts), axis=1, dtype=jnp.uint32))
    return keys


def distinct(sequences: jax.Array, valid: jax.Array) -> Distinct:
    """The distinct sequences among the valid rows of ``sequences`` [R, H] of contact indices
    (``valid`` [R]).

    An expansion's random completions repeat: deep nodes leave few steps to draw (from depth
    H − 1 every completion is the same), so its M rollouts hold far fewer distinct schedules
    than M. Solving each once, weighted by how often it was drawn, gives the same mean and
    minimum as solving all M. Rows are sorted lexicographically (one sort, on the packed
    sequences alone), so equal sequences are adjacent; a run of equal rows is a distinct
    sequence if one of them is valid, and the ids count those runs in order.
    """
    rows = sequences.shape[0]
    order = jnp.lexsort(tuple(reversed(_sort_keys(sequences))))
    ordered, ordered_valid = sequences[order], valid[order]
    starts = jnp.concatenate([jnp.ones(1, bool), jnp.any(ordered[1:] != ordered[:-1], axis=1)])
    run = jnp.cumsum(starts) - 1                                  # [R] run of each sorted row
    counted = jax.ops.segment_max(ordered_valid.astype(jnp.int32), run,
                                  num_segments=rows) > 0          # [R] runs with a valid row
    run_id = jnp.cumsum(counted) - 1                              # [R] id of each counted run
    group = jnp.maximum(run_id[run], 0).astype(jnp.int32)         # [R] id of each sorted row
    index = jnp.zeros(rows, jnp.int32).at[order].set(group)
    first = jnp.zeros(rows, jnp.int32).at[jnp.where(starts & counted[run], group, rows)].set(
        order.astype(jnp.int32), mode="drop")
    weight = jax.ops.segment_sum(ordered_valid.astype(jnp.float32),
                                 jnp.where(ordered_valid, group, rows), num_segments=rows)
    return Distinct(first, index, weight, jnp.sum(counted).astype(jnp.int32))


def rollout_qps(problem: condensed.Problem, sequences: jax.Array, weights: jax.Array,
                setup: MPCSetup, tree_dt: float, shared: bool = True,
                prediction: condensed.WrenchPrediction | None = None) -> condensed.QP:
    """The MPC QPs of complete sequences [B, H] (contact indices, one per tree step): sharing P
    and A (``condensed.build_shared_qps``, ``weights`` [B] shaping the shared model) or each
    its own (``condensed.build_exact_qps``); ``prediction``: the problem's
    ``condensed.wrench_prediction`` (computed here where None)."""
    schedules = contact.to_schedule(jnp.asarray(contact.CONTACTS)[sequences], tree_dt,
                                    setup.mpc.dt)
    if shared:
        return condensed.build_shared_qps(problem, schedules, setup.robot, setup.mpc,
                                          weights=weights, prediction=prediction)
    return condensed.build_exact_qps(problem, schedules, setup.robot, setup.mpc,
                                     prediction=prediction)


def rollout_costs(problem: condensed.Problem, root: contact.ContactState, sequences: jax.Array,
                  weights: jax.Array, setup: MPCSetup, tree_dt: float, swing_weight: float,
                  reference_swing_time: float, solver: admm.Settings | None = None,
                  shared: bool = True,
                  prediction: condensed.WrenchPrediction | None = None) -> RolloutCosts:
    """Scores complete sequences [B, H] by one batched QP solve + swing-time cost.

    ``shared``: the rollouts share P and A (one factorisation; the moment arms of the batch's
    mean stance feet), or each has its exact QP (one factorisation per rollout).
    ``weights`` [B] say which rollouts count (0: padding, ignored by the shared model).
    ``prediction``: the problem's ``condensed.wrench_prediction`` (computed here where None).
    """
    solver = setup.solver if solver is None else solver
    qps = rollout_qps(problem, sequences, weights, setup, tree_dt, shared, prediction)
    solution = admm.solve(qps.P, qps.q, qps.A, qps.l, qps.u, **dataclasses.asdict(solver))
    # P̃ = QP.cost(x): the solver's objective at x (computed anyway) plus the constant.
    tracking = (solution.objective + qps.constant).astype(jnp.float32)
    swing = jax.vmap(lambda s: swing_time_cost(s, root, tree_dt, swing_weight,
                                               reference_swing_time))(sequences)
    return RolloutCosts(tracking + swing, tracking, swing, solution.status)
