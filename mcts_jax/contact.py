"""Contact states, their timers and the timing rules of the tree search (paper Sec. II-B).

A contact state says, per leg (FL, FR, RL, RR), whether the foot is in stance, and for how long it
has been in swing or in stance. Of the 2⁴ next contacts, a leg may only change phase once its
current phase has lasted the minimum swing time (0.24 s) or minimum stance time (0.16 s).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

NUM_LEGS = 4
NUM_CONTACTS = 2**NUM_LEGS
# CONTACTS[k] is the contact of index k: leg i is in stance iff bit i of k is set.
CONTACTS = np.array([[(k >> leg) & 1 for leg in range(NUM_LEGS)] for k in range(NUM_CONTACTS)],
                    dtype=bool)
_TIME_TOLERANCE = 1e-4      # s: timers summed from 1 ms physics steps in float32 drift by ~1e-6


@dataclasses.dataclass(frozen=True)
class TimingRules:
    """Which contact transitions the search may take.

    Attributes:
      min_swing_time: a swing leg may touch down only after this long in swing [s].
      min_stance_time: a stance leg may lift off only after this long in stance [s].
      forbid_flight: if set, at least one foot must be in stance (no flight phase).
      max_swing_legs: at most this many legs in swing at once (4: no limit).
    """

    min_swing_time: float = 0.24
    min_stance_time: float = 0.16
    forbid_flight: bool = False
    max_swing_legs: int = 4

    def __post_init__(self):
        if self.min_swing_time < 0 or self.min_stance_time < 0:
            raise ValueError("minimum swing and stance times must be non-negative")
        if not 0 <= self.max_swing_legs <= NUM_LEGS:
            raise ValueError(f"max_swing_legs must lie in [0, 4], got {self.max_swing_legs}")


class ContactState(NamedTuple):
    """Per-leg contact and phase timers (a pytree; add leading axes to batch).

    Attributes:
      contact: [4] bool, True = stance.
      swing_time: [4] time spent in the current swing (0 in stance) [s].
      stance_time: [4] time spent in the current stance (0 in swing) [s].
    """

    contact: jax.Array
    swing_time: jax.Array
    stance_time: jax.Array

    @classmethod
    def create(cls, contact, swing_time=None, stance_time=None) -> ContactState:
        contact = jnp.asarray(contact, bool)
        zeros = jnp.zeros(contact.shape, jnp.float32)
        swing = zeros if swing_time is None else jnp.asarray(swing_time, jnp.float32)
        stance = zeros if stance_time is None else jnp.asarray(stance_time, jnp.float32)
        return cls(contact, jnp.where(contact, 0.0, swing), jnp.where(contact, stance, 0.0))


def contact_index(contact: jax.Array) -> jax.Array:
    """[..., 4] bool → [...] index into CONTACTS."""
    return jnp.sum(contact.astype(jnp.int32) << jnp.arange(NUM_LEGS), axis=-1)


def feasible_contacts(state: ContactState, rules: TimingRules) -> jax.Array:
    """[16] bool: which next contacts respect the timing rules from ``state``."""
    candidates = jnp.asarray(CONTACTS)                                   # [16, 4]
    may_land = state.swing_time >= rules.min_swing_time - _TIME_TOLERANCE
    may_lift = state.stance_time >= rules.min_stance_time - _TIME_TOLERANCE
    changes = candidates != state.contact[None, :]
    allowed = jnp.where(state.contact[None, :], may_lift[None, :], may_land[None, :])
    ok = jnp.all(~changes | allowed, axis=1)
    swing_legs = jnp.sum(~candidates, axis=1)
    ok &= swing_legs <= rules.max_swing_legs
    if rules.forbid_flight:
        ok &= swing_legs < NUM_LEGS
    return ok


def advance(state: ContactState, contact: jax.Array, duration: float) -> ContactState:
    """The contact state after holding ``contact`` [4] for ``duration`` seconds."""
    contact = jnp.asarray(contact, bool)
    same = contact == state.contact
    swing = jnp.where(contact, 0.0, jnp.where(same, state.swing_time, 0.0) + duration)
    stance = jnp.where(contact, jnp.where(same, state.stance_time, 0.0) + duration, 0.0)
    return ContactState(contact, swing, stance)


def uniform_choice(u: jax.Array, mask: jax.Array) -> jax.Array:
    """The index of the ⌊u·k⌋-th set entry of ``mask`` [..., C] (k set entries), for ``u``
    [...] uniform in [0, 1): an index drawn uniformly among the set ones (0 where none is)."""
    size = mask.shape[-1]
    # The running count of set entries, as a product with a triangle of ones (a cumsum of 16
    # entries is a reduce-window on XLA:CPU, several times slower).
    running = mask.astype(jnp.float32) @ jnp.asarray(np.triu(np.ones((size, size), np.float32)))
    count = running[..., -1]
    rank = jnp.minimum(jnp.floor(u * count), jnp.maximum(count - 1, 0))
    return jnp.argmax(running > rank[..., None], axis=-1).astype(jnp.int32)


def policy_contacts(state: ContactState, rules: TimingRules,
                    max_swing_legs: int = NUM_LEGS) -> jax.Array:
    """[16] bool: the contacts a random completion draws among from ``state``: the feasible
    ones with at most ``max_swing_legs`` legs in swing, or all feasible ones where none has
    so few."""
    mask = feasible_contacts(state, rules)
    few = mask & (jnp.sum(~jnp.asarray(CONTACTS), axis=1) <= max_swing_legs)
    return jnp.where(jnp.any(few), few, mask)


def random_completion(key: jax.Array, state: ContactState, length: int, duration: float,
                      rules: TimingRules, max_swing_legs: int = NUM_LEGS) -> jax.Array:
    """A random continuation of ``length`` contacts, each drawn uniformly among the feasible ones
    with at most ``max_swing_legs`` legs in swing (among all feasible ones where the timing
    rules leave none with so few: :func:`policy_contacts`; the continuation always obeys
    ``rules``).

    One uniform number a step (:func:`uniform_choice`), all drawn at once: the search draws
    16·M completions an expansion, and a categorical draw (16 Gumbel numbers a step, each a
    Threefry hash) cost more than the rest of the expansion's bookkeeping together.

    Returns:
      [length, 4] bool contacts (each held for ``duration``).
    """
    def step(state, u):
        mask = policy_contacts(state, rules, max_swing_legs)
        contact = jnp.asarray(CONTACTS)[uniform_choice(u, mask)]
        return advance(state, contact, duration), contact

    _, contacts = jax.lax.scan(step, state, jax.random.uniform(key, (length,)), unroll=True)
    return contacts


def schedule_ratio(tree_dt: float, mpc_dt: float) -> int:
    """MPC steps per tree step; raises ValueError unless tree_dt is a multiple of mpc_dt."""
    ratio = round(tree_dt / mpc_dt) if mpc_dt > 0 else 0
    if ratio < 1 or abs(ratio * mpc_dt - tree_dt) > 1e-9:
        raise ValueError(f"the tree step {tree_dt} s must be a multiple of the MPC step {mpc_dt} s")
    return ratio


def to_schedule(sequence: jax.Array, tree_dt: float, mpc_dt: float) -> jax.Array:
    """[H, 4] contacts of the tree (each held tree_dt) → [H·tree_dt/mpc_dt, 4] MPC schedule."""
    return jnp.repeat(sequence, schedule_ratio(tree_dt, mpc_dt), axis=-2)
