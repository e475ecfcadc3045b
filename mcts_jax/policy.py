"""The action-policy (AP) planner, the paper's learned baseline (Sec. III): no tree search and
no QP — a network that predicts the planner's next contact from a node's features
(``value.node_features``) is queried successively along the sequence, each time masked by the
timing rules' feasible contacts (``contact.feasible_contacts``), and its most likely contact
taken, H times.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from mcts_jax import contact, value
from mcts_jax.search import PlannerConfig, PlanResult, Root, Status, check_inputs, valid_root
from mcts_jax.tree import init_tree
from mpc_jax.mpc import MPCSetup

# (params, features [K, 30 + 4H]) -> logits [K, 16] over the next contact.
PolicyFunction = Callable[[Any, jax.Array], jax.Array]


def rollout_policy(params: Any, root: Root, *, config: PlannerConfig,
                   policy_fn: PolicyFunction) -> tuple[jax.Array, jax.Array]:
    """(sequence [H] contact indices, its log-probability under the masked policy)."""
    features = value.root_features(root.problem, root.timers)

    def step(carry, depth):
        state, sequence, log_probability = carry
        logits = policy_fn(params, value.node_features(features, sequence)[None])[0]
        masked = jnp.where(contact.feasible_contacts(state, config.timing), logits, -jnp.inf)
        index = jnp.argmax(masked).astype(jnp.int32)
        log_probability += jax.nn.log_softmax(masked)[index]
        state = contact.advance(state, jnp.asarray(contact.CONTACTS)[index], config.tree_dt)
        return (state, sequence.at[depth].set(index), log_probability), None

    start = (root.timers, jnp.full(config.depth, -1, jnp.int32), jnp.zeros((), jnp.float32))
    (_, sequence, log_probability), _ = jax.lax.scan(step, start, jnp.arange(config.depth))
    return sequence, log_probability


@functools.partial(jax.jit, static_argnames=("config", "setup", "policy_fn"))
def plan(key: jax.Array, root: Root, params: Any, *, config: PlannerConfig, setup: MPCSetup,
         policy_fn: PolicyFunction) -> PlanResult:
    """The AP's contact sequence from ``root`` (``search.plan``'s signature; ``key`` unused:
    the policy is deterministic).

    Returns a :class:`search.PlanResult` whose ``cost`` is the sequence's negative
    log-probability under the masked policy (no cost model is evaluated), ``expansions`` the H
    queries, ``qps`` 0 and ``tree`` the root alone. A root with non-finite values or negative
    timers gives status FAILED and the current contact held.
    """
    check_inputs(root, config, setup)
    sequence, log_probability = rollout_policy(params, root, config=config, policy_fn=policy_fn)
    valid = valid_root(root)
    current = contact.contact_index(root.timers.contact)
    sequence = jnp.where(valid, sequence, current)
    contacts = jnp.asarray(contact.CONTACTS)[sequence]
    return PlanResult(contacts, contact.to_schedule(contacts, config.tree_dt, setup.mpc.dt),
                      contacts[0], jnp.where(valid, -log_probability, jnp.inf),
                      jnp.where(valid, Status.CONVERGED, Status.FAILED).astype(jnp.int32),
                      jnp.asarray(config.depth, jnp.int32), jnp.ones((), jnp.int32),
                      jnp.zeros((), jnp.int32), init_tree(root.timers, 1, config.depth))
