"""Exhaustive enumeration of the feasible contact sequences of a short horizon, scored exactly.

The oracle the planner is measured against (tests, ``mcts-gait bench optimality``): every
sequence the timing rules allow, each scored by its own condensed QP (no shared-P approximation)
plus the swing-time cost. 16^H candidates: keep H ≤ 3.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mcts_jax import contact, simulate
from mcts_jax.search import PlannerConfig, Root, plan
from mpc_jax import condensed, footholds, reference
from mpc_jax.mpc import MPCSetup


def feasible_sequences(timers: contact.ContactState, config: PlannerConfig) -> np.ndarray:
    """[S, H] every contact-index sequence the timing rules allow from ``timers``: all 16^H
    sequences, filtered by replaying the rules along each."""
    candidates = np.stack(np.meshgrid(*[np.arange(contact.NUM_CONTACTS)] * config.depth,
                                      indexing="ij"), -1).reshape(-1, config.depth)
    mask = allowed(timers, jnp.asarray(candidates, jnp.int32), config)
    return candidates[np.asarray(mask)].astype(np.int32)


@functools.partial(jax.jit, static_argnames=("config",))
def allowed(timers: contact.ContactState, sequences: jax.Array,
            config: PlannerConfig) -> jax.Array:
    """[S] bool: which sequences [S, H] of contact indices the timing rules allow from
    ``timers`` (replayed step by step)."""
    def one(sequence):
        def step(carry, index):
            state, ok = carry
            ok &= contact.feasible_contacts(state, config.timing)[index]
            state = contact.advance(state, jnp.asarray(contact.CONTACTS)[index], config.tree_dt)
            return (state, ok), None
        (_, ok), _ = jax.lax.scan(step, (timers, jnp.asarray(True)), sequence)
        return ok
    return jax.vmap(one)(sequences)


def exact_costs(root: Root, sequences: np.ndarray, config: PlannerConfig, setup: MPCSetup,
                bucket: int = 256) -> np.ndarray:
    """[S] exact cost of each sequence: its own condensed QP + swing cost (the planner's solver
    settings, so that both score with the same QP cost). Solved in padded batches of ``bucket``
    (one compilation)."""
    costs = []
    for start in range(0, len(sequences), bucket):
        chunk = sequences[start:start + bucket]
        padded = np.concatenate([chunk, np.repeat(chunk[:1], bucket - len(chunk), 0)])
        costs.append(np.asarray(_exact_costs(root, jnp.asarray(padded), config, setup))[
            :len(chunk)])
    return np.concatenate(costs)


@functools.partial(jax.jit, static_argnames=("config", "setup"))
def _exact_costs(root, sequences, config, setup):
    return simulate.rollout_costs(root.problem, root.timers, sequences,
                                  jnp.ones(sequences.shape[0]), setup, config.tree_dt,
                                  config.swing_weight, config.reference_swing_time,
                                  shared=False).total


def random_root(rng: np.random.Generator, setup: MPCSetup) -> Root:
    """A seeded random root: a robot near a 0.3 m/s walk with random contacts and timers."""
    state = np.array([0, 0, 0.35, 0.3, 0, 0, 0, 0, 0, 0, 0, 0.0])
    state += rng.normal(size=12) * [0.01, 0.01, 0.015, 0.1, 0.25, 0.05, 0.04, 0.04, 0.05, 0.2,
                                    0.2, 0.2]
    state = jnp.asarray(state, jnp.float32)
    ref = reference.reference_trajectory(state, reference.Command.create(0.3), setup.mpc.horizon,
                                         setup.mpc.dt)
    stance = rng.random(4) < 0.5
    swing_time = np.where(stance, 0.0, rng.choice([0.08, 0.16, 0.24, 0.32], 4))
    stance_time = np.where(stance, rng.choice([0.08, 0.16, 0.24], 4), 0.0)
    timers = contact.ContactState.create(stance, swing_time, stance_time)
    feet = footholds.nominal_feet(state, setup.robot) + jnp.asarray(
        rng.normal(size=(4, 3)) * [0.03, 0.02, 0], jnp.float32)
    feet = feet.at[:, 2].set(jnp.where(jnp.asarray(stance), 0.0, 0.05))
    return Root(condensed.Problem(state, ref, timers.contact, feet), timers)


def optimality(roots: list[Root], config: PlannerConfig, setup: MPCSetup,
               seed: int = 0) -> dict:
    """How good the planner's plans are against the exhaustive optimum, per root: the plan's
    exact cost over the optimum's, and the fraction of feasible sequences strictly better.
    ``good`` counts the roots within 5 % of the optimum or in the best 5 % of sequences."""
    ratios, better = [], []
    for i, root in enumerate(roots):
        sequences = feasible_sequences(root.timers, config)
        costs = exact_costs(root, sequences, config, setup)
        result = plan(jax.random.key(seed + i), root, config=config, setup=setup)
        chosen = np.asarray(contact.contact_index(result.sequence))
        cost = costs[np.flatnonzero((sequences == chosen).all(1))[0]]
        ratios.append(float(cost / costs.min()))
        better.append(float(np.mean(costs < cost)))
    ratios, better = np.array(ratios), np.array(better)
    return {"roots": len(roots), "good": int(np.sum((ratios <= 1.05) | (better <= 0.05))),
            "within_5_percent": int(np.sum(ratios <= 1.05)),
            "in_best_5_percent": int(np.sum(better <= 0.05)),
            "cost_over_optimum_median": float(np.median(ratios)),
            "cost_over_optimum_max": float(ratios.max()),
            "better_fraction_mean": float(better.mean())}
