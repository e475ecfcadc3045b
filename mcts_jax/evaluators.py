"""Evaluators: how the search scores the nodes it adds (the simulation step of the paper's
Sec. II, and its learned replacements of Sec. III).

The search (``mcts_jax.search``) only selects, writes nodes and backpropagates; the costs of new
nodes come from an evaluator, a callable (as mctx's ``search`` takes a ``recurrent_fn``)::

    evaluate(params, key, root, sequences [K, H], mask [K]) -> Evaluation

``sequences`` are the new nodes' contact sequences from the root (contact indices, ``UNSET`` = −1
beyond a node's depth), ``mask`` says which of the K slots are real nodes (the others are padding
and are not scored). ``params`` are the evaluator's learned parameters (None for rollouts).

Three evaluators:

- :class:`Rollouts`: M random completions of each node's sequence scored by one batched QP solve
  (Eq. 3; ``mcts_jax.simulate``), P̄_n = their mean (or minimum) cost — the vanilla planner;
- :class:`ValueOnly`: the value function P̄_vf of the node's features (``value.node_features``);
- :class:`Hybrid`: P_n = α·P̄_n + (1 − α)·P̄_vf (``value.mix``), the paper's hybrid planner.

``for_planner(config, setup, value_fn)`` picks the one a planner config asks for.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from mcts_jax import contact, simulate, value
from mpc_jax import admm
from mpc_jax.mpc import MPCSetup

if TYPE_CHECKING:                                      # the search imports this module
    from mcts_jax.search import PlannerConfig, Root

UNSET = -1


class Evaluation(NamedTuple):
    """The scores of K nodes (each [K] unless stated).

    Attributes:
      cost: P_n, the node cost the search backpropagates (masked slots: +inf).
      rollout_cost: P̄_n from rollouts (NaN: not simulated).
      value_cost: P̄_vf from the value function (NaN: none).
      completion: [K, H] int32 the cheapest complete sequence through the node found (without
        rollouts: the node's last contact held to the horizon).
      completion_cost: its cost, QP + swing-time (+inf: no rollout).
      qps: [] int32 QPs solved (the padding of the rollout buckets included).
    """

    cost: jax.Array
    rollout_cost: jax.Array
    value_cost: jax.Array
    completion: jax.Array
    completion_cost: jax.Array
    qps: jax.Array


def node_depths(sequences: jax.Array) -> jax.Array:
    """[K] depth d of each node (its number of set contacts)."""
    return jnp.sum(sequences >= 0, axis=-1).astype(jnp.int32)


def node_state(timers: contact.ContactState, sequence: jax.Array,
               tree_dt: float) -> contact.ContactState:
    """The contact state after the node's sequence [H] from the root's ``timers`` (the same
    chain of ``contact.advance`` as the tree's own, so the same numbers)."""
    def step(state, index):
        after = contact.advance(state, jnp.asarray(contact.CONTACTS)[jnp.maximum(index, 0)],
                                tree_dt)
        return jax.tree.map(lambda a, b: jnp.where(index >= 0, a, b), after, state), None
    return jax.lax.scan(step, timers, sequence)[0]


def held_completion(sequences: jax.Array) -> jax.Array:
    """[K, H] each node's sequence continued with its last contact to the horizon."""
    depths = node_depths(sequences)
    last = jnp.take_along_axis(sequences, jnp.maximum(depths - 1, 0)[:, None], axis=1)
    steps = jnp.arange(sequences.shape[-1])
    return jnp.where(steps[None] < depths[:, None], sequences, last)


def rollout_solver(config: PlannerConfig, setup: MPCSetup) -> admm.Settings:
    """The solver settings of the rollouts' QPs: the MPC's, capped at ``rollout_max_iter``
    iterations and without the infeasibility certificates, which these QPs never need: every
    condensed QP is feasible (zero forces meet its constraints) and bounded (its force bounds
    enclose a bounded set)."""
    return dataclasses.replace(setup.solver, max_iter=config.rollout_max_iter,
                               detect_infeasibility=False)


def _no_rollouts(sequences: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    count = sequences.shape[0]
    return (jnp.full(count, jnp.nan, jnp.float32), held_completion(sequences),
            jnp.full(count, jnp.inf, jnp.float32))


def _bucket_sizes(total: int, buckets: tuple[int, ...], unit: int) -> list[int]:
    """The batch sizes of ``buckets`` (each per 16 of the ``total`` slots, in ``unit``s per
    slot), and the whole ``total``·``unit``."""
    groups = max(total // contact.NUM_CONTACTS, 1)
    return sorted({min(b * groups, total * unit) for b in buckets} | {total * unit})


def _in_smallest_bucket(sizes: list[int], count: jax.Array, branch) -> tuple[jax.Array, Any]:
    """(index, result) of ``branch(size)()`` for the smallest of ``sizes`` that holds
    ``count``, chosen with ``lax.switch`` (one compiled branch per size)."""
    index = jnp.minimum(jnp.searchsorted(jnp.asarray(sizes), count), len(sizes) - 1)
    return index, jax.lax.switch(index, [branch(size) for size in sizes])


@dataclasses.dataclass(frozen=True)
class Rollouts:
    """Scores nodes by M random completions each and one batched QP solve (the vanilla
    planner). Uses the config's ``rollouts``, ``rollout_statistic``, ``rollout_max_iter``,
    ``child_buckets``, ``rollout_buckets``, ``rollout_model``, timing rules, rollout policy
    (``rollout_max_swing_legs``) and swing-time cost.

    Only the masked-in nodes are simulated: they are packed first and their completions drawn
    for the smallest of ``child_buckets`` (sizes out of every 16 slots) that holds them. Each
    distinct completion is then solved once (``simulate.distinct``: deep nodes draw the same
    few completions over and over), weighted by how often it was drawn in the shared model,
    in the smallest of ``rollout_buckets`` (QPs per 16 slots; 16·M always one) that holds
    them: one compiled solve per size, chosen with ``lax.switch``. Every rollout keeps the
    cost of its sequence, so P̄_n is the mean (or minimum) over all M as in Eq. 3.
    """

    config: PlannerConfig
    setup: MPCSetup

    def __post_init__(self):
        if self.config.rollouts < 1:
            raise ValueError(f"rollout evaluation needs rollouts ≥ 1, got "
                             f"{self.config.rollouts}")

    def __call__(self, params: Any, key: jax.Array, root: Root, sequences: jax.Array,
                 mask: jax.Array) -> Evaluation:
        config, total = self.config, sequences.shape[0]
        rollouts, depth = config.rollouts, config.depth
        depths = node_depths(sequences)
        actions = jnp.take_along_axis(sequences, jnp.maximum(depths - 1, 0)[:, None], 1)[:, 0]
        order = admm.stable_partition(mask)                        # the real nodes first
        live = mask[order]
        solver = rollout_solver(config, self.setup)
        statistic = jnp.min if config.rollout_statistic == "min" else jnp.mean

        def draw(size):
            """[total, M, H] completions of the first ``size`` packed slots (the last one
            repeated beyond)."""
            def run():
                chosen = order[:size]
                states = jax.vmap(lambda s: node_state(root.timers, s, config.tree_dt))(
                    sequences[chosen])
                full = simulate.complete(key, sequences[chosen], depths[chosen] - 1,
                                         actions[chosen], states, rollouts, config.tree_dt,
                                         config.timing, config.rollout_max_swing_legs)
                return full[jnp.minimum(jnp.arange(total), size - 1)]
            return run

        _, drawn = _in_smallest_bucket(_bucket_sizes(total, config.child_buckets, 1),
                                       jnp.sum(mask), draw)
        rows = drawn.reshape(total * rollouts, depth)
        unique = simulate.distinct(rows, jnp.repeat(live, rollouts))

        def solve(size):
            """The cost [total·M] of every row, from one solve of ``size`` distinct rows."""
            def run():
                costs = simulate.rollout_costs(
                    root.problem, root.timers, rows[unique.first[:size]], unique.weight[:size],
                    self.setup, config.tree_dt, config.swing_weight,
                    config.reference_swing_time, solver, config.rollout_model == "shared",
                    root.prediction)
                return costs.total[jnp.minimum(unique.index, size - 1)]
            return run

        qp_sizes = _bucket_sizes(total, config.rollout_buckets, rollouts)
        index, costs = _in_smallest_bucket(qp_sizes, unique.count, solve)
        totals = costs.reshape(total, rollouts)
        best = jnp.take_along_axis(drawn, jnp.argmin(totals, axis=1)[:, None, None], axis=1)[:, 0]
        slots = jnp.where(live, order, total)
        inf = jnp.full(total, jnp.inf, jnp.float32)
        mean = inf.at[slots].set(statistic(totals, axis=1), mode="drop")
        completion = jnp.full((total, depth), UNSET, jnp.int32).at[slots].set(best, mode="drop")
        best_cost = inf.at[slots].set(jnp.min(totals, axis=1), mode="drop")
        qps = jnp.asarray(qp_sizes, jnp.int32)[index]
        return Evaluation(mean, mean, jnp.full(total, jnp.nan, jnp.float32), completion,
                          best_cost, qps)


@dataclasses.dataclass(frozen=True)
class ValueOnly:
    """Scores nodes by a value function ``value_fn(params, features [K, 30 + 4H]) -> [K]``
    of their features (``value.node_features``); no QP is solved."""

    value_fn: value.ValueFunction

    def __call__(self, params: Any, key: jax.Array, root: Root, sequences: jax.Array,
                 mask: jax.Array) -> Evaluation:
        features = value.node_features(value.root_features(root.problem, root.timers),
                                       sequences)
        estimate = self.value_fn(params, features).reshape(-1).astype(jnp.float32)
        rollout_cost, completion, completion_cost = _no_rollouts(sequences)
        return Evaluation(jnp.where(mask, estimate, jnp.inf), rollout_cost,
                          jnp.where(mask, estimate, jnp.nan), completion, completion_cost,
                          jnp.zeros((), jnp.int32))


@dataclasses.dataclass(frozen=True)
class Hybrid:
    """P_n = α·P̄_n + (1 − α)·P̄_vf: rollouts and the value function on the same nodes."""

    rollouts: Rollouts
    value: ValueOnly
    alpha: float

    def __post_init__(self):
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"the hybrid mix α must lie in [0, 1], got {self.alpha}")

    def __call__(self, params: Any, key: jax.Array, root: Root, sequences: jax.Array,
                 mask: jax.Array) -> Evaluation:
        simulated = self.rollouts(None, key, root, sequences, mask)
        estimated = self.value(params, key, root, sequences, mask)
        cost = value.mix(simulated.rollout_cost, estimated.value_cost, self.alpha)
        return simulated._replace(cost=jnp.where(mask, cost, jnp.inf),
                                  value_cost=estimated.value_cost)


# (params, key, root, sequences [K, H], mask [K]) -> Evaluation; must be hashable (a static
# argument of the jitted search), as the frozen dataclasses above are.
Evaluator = Callable[[Any, jax.Array, "Root", jax.Array, jax.Array], Evaluation]


def for_planner(config: PlannerConfig, setup: MPCSetup,
                value_fn: value.ValueFunction | None = None) -> Evaluator:
    """The evaluator of a planner config: rollouts alone (no value function), the value
    function alone (``rollouts: 0``) or the hybrid of both with α = ``value_mix``."""
    if value_fn is None:
        return Rollouts(config, setup)
    if config.rollouts == 0:
        return ValueOnly(value_fn)
    return Hybrid(Rollouts(config, setup), ValueOnly(value_fn), config.value_mix)


def late_for_planner(config: PlannerConfig,
                     value_fn: value.ValueFunction | None = None) -> Evaluator | None:
    """The evaluator the budgeted search switches to when its time runs short: the value
    function alone for a hybrid planner, none otherwise (``search.plan_with_budget``)."""
    return ValueOnly(value_fn) if value_fn is not None and config.rollouts > 0 else None
