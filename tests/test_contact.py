"""Contact timers and the timing rules of the search, against hand-worked cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcts_jax import contact

RULES = contact.TimingRules()          # 0.24 s swing, 0.16 s stance


def feasible(stance, swing_time, stance_time, rules=RULES):
    state = contact.ContactState.create(stance, swing_time, stance_time)
    return np.asarray(contact.feasible_contacts(state, rules))


def indices(mask):
    return set(np.flatnonzero(mask).tolist())


def test_contact_index_round_trips():
    for k in range(16):
        assert int(contact.contact_index(jnp.asarray(contact.CONTACTS[k]))) == k
    assert contact.CONTACTS[15].all() and not contact.CONTACTS[0].any()
    assert contact.CONTACTS[1].tolist() == [True, False, False, False]     # bit 0 = FL


def test_fresh_stance_keeps_every_foot_down():
    mask = feasible([1, 1, 1, 1], [0, 0, 0, 0], [0.1, 0.1, 0.1, 0.1])
    assert indices(mask) == {15}


def test_long_stance_lets_any_foot_lift():
    assert feasible([1, 1, 1, 1], [0] * 4, [0.2] * 4).all()


def test_young_swing_must_continue():
    # FL has swung 0.1 s (< 0.24): it stays in swing; the others may lift.
    mask = feasible([0, 1, 1, 1], [0.1, 0, 0, 0], [0, 0.2, 0.2, 0.2])
    assert indices(mask) == {k for k in range(16) if not contact.CONTACTS[k][0]}
    # ... and one foot's young stance (RR, 0.08 s) keeps RR down as well.
    mask = feasible([0, 1, 1, 1], [0.1, 0, 0, 0], [0, 0.2, 0.2, 0.08])
    assert indices(mask) == {k for k in range(16) if not contact.CONTACTS[k][0]
                             and contact.CONTACTS[k][3]}


def test_thresholds_are_inclusive():
    # A swing of exactly the minimum (three steps of 0.08 s) may end.
    state = contact.ContactState.create([0, 1, 1, 1], [0.0, 0, 0, 0], [0, 0.1, 0.1, 0.1])
    for _ in range(3):
        state = contact.advance(state, jnp.array([False, True, True, True]), 0.08)
    mask = np.asarray(contact.feasible_contacts(state, RULES))
    assert mask[15] and mask[14]


def test_optional_rules():
    everything = feasible([0, 0, 0, 0], [0.3] * 4, [0] * 4)
    assert everything.all()
    no_flight = feasible([0, 0, 0, 0], [0.3] * 4, [0] * 4,
                         contact.TimingRules(forbid_flight=True))
    assert indices(no_flight) == set(range(1, 16))
    two_swing = feasible([1, 1, 1, 1], [0] * 4, [0.3] * 4,
                         contact.TimingRules(max_swing_legs=2))
    assert indices(two_swing) == {k for k in range(16) if (~contact.CONTACTS[k]).sum() <= 2}


def test_advance_updates_timers():
    state = contact.ContactState.create([1, 0, 1, 0], [0, 0.2, 0, 0.1], [0.3, 0, 0.1, 0])
    state = contact.advance(state, jnp.array([0, 1, 1, 0], bool), 0.08)
    np.testing.assert_allclose(state.swing_time, [0.08, 0, 0, 0.18], atol=1e-6)
    np.testing.assert_allclose(state.stance_time, [0, 0.08, 0.18, 0], atol=1e-6)


def test_random_completions_respect_the_rules():
    rules = contact.TimingRules()
    state = contact.ContactState.create([1, 0, 0, 1], [0, 0.16, 0.08, 0], [0.2, 0, 0, 0.08])
    completions = jax.vmap(lambda k: contact.random_completion(k, state, 12, 0.08, rules))(
        jax.random.split(jax.random.key(0), 200))
    seen = set()
    for sequence in np.asarray(completions):
        current = state
        for step in sequence:
            index = int(contact.contact_index(jnp.asarray(step)))
            assert contact.feasible_contacts(current, rules)[index]
            seen.add(index)
            current = contact.advance(current, jnp.asarray(step), 0.08)
    assert len(seen) > 8           # uniform draws reach many contacts


def test_the_rollout_policy_limits_legs_in_swing_unless_the_rules_force_more():
    rules = contact.TimingRules()
    keys = jax.random.split(jax.random.key(1), 200)

    def swing_legs(state, max_swing_legs):
        completions = jax.vmap(lambda k: contact.random_completion(
            k, state, 8, 0.08, rules, max_swing_legs))(keys)
        counts = []
        for sequence in np.asarray(completions):
            current = state
            for step in sequence:
                assert contact.feasible_contacts(current, rules)[
                    int(contact.contact_index(jnp.asarray(step)))]
                current = contact.advance(current, jnp.asarray(step), 0.08)
            counts.append((~sequence).sum(axis=1))
        return np.array(counts)                                       # [200, 8]

    standing = contact.ContactState.create([1, 1, 1, 1], stance_time=[0.2] * 4)
    assert swing_legs(standing, 2).max() == 2
    assert swing_legs(standing, 4).max() == 4                          # the paper's uniform draw
    # three legs just lifted (locked in swing for 0.24 s), the fourth past its minimum stance:
    # no allowed contact has ≤ 2 legs in swing at first, so all allowed ones are drawn from
    locked = contact.ContactState.create([0, 0, 0, 1], [0.08, 0.08, 0.08, 0], [0, 0, 0, 0.2])
    counts = swing_legs(locked, 2)
    assert set(counts[:, 0]) == {3, 4} and set(counts[:, 1]) == {3, 4}
    assert counts[:, 2:].max() <= 2                 # once the swings may end: at most two


def test_schedule_repeats_each_tree_step():
    sequence = jnp.asarray(contact.CONTACTS[[15, 9, 6]])
    schedule = contact.to_schedule(sequence, 0.08, 0.04)
    assert schedule.shape == (6, 4)
    np.testing.assert_array_equal(schedule[::2], sequence)
    np.testing.assert_array_equal(schedule[1::2], sequence)
    with pytest.raises(ValueError, match="multiple"):
        contact.to_schedule(sequence, 0.1, 0.04)


def test_uniform_choice_gives_each_set_entry_an_equal_share():
    """Evenly spaced u in [0, 1) land on every set entry equally often, never on an unset one;
    an empty mask gives 0."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        mask = rng.random(16) < 0.4
        mask[rng.integers(16)] = True
        draws = 100 * int(mask.sum())
        u = (np.arange(draws) + 0.5) / draws
        chosen = np.asarray(contact.uniform_choice(jnp.asarray(u, jnp.float32),
                                                   jnp.broadcast_to(jnp.asarray(mask),
                                                                    (draws, 16))))
        np.testing.assert_array_equal(np.bincount(chosen, minlength=16), 100 * mask)
    assert int(contact.uniform_choice(jnp.float32(0.7), jnp.zeros(16, bool))) == 0


def test_random_completions_draw_uniformly_among_the_allowed_contacts():
    """From a robot standing long enough to lift any legs, the first contact of 4,000 seeded
    completions (the paper's policy, any number of legs in swing) is each of the 16 about
    equally often: within 5 standard deviations of 250."""
    standing = contact.ContactState.create([1, 1, 1, 1], stance_time=[0.2] * 4)
    keys = jax.random.split(jax.random.key(7), 4000)
    first = jax.vmap(lambda k: contact.random_completion(k, standing, 2, 0.08,
                                                         contact.TimingRules()))(keys)[:, 0]
    counts = np.bincount(np.asarray(contact.contact_index(first)), minlength=16)
    assert np.all(np.abs(counts - 250) < 5 * np.sqrt(4000 * (1 / 16) * (15 / 16)))
