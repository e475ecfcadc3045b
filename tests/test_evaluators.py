"""The evaluators the search scores nodes with: rollouts, value function alone, hybrid.

``data/search_reference_trees.npz`` holds trees of the search as it was before the evaluators
were split out of it (commit 4615968: the MPC scorer built into ``expand``, the value function
threaded through ``plan``), for root 3 of ``test_planner.roots`` and key 7; the split must give
the same trees, from the same completions (drawn then by a categorical draw a step, which
:func:`categorical_completion` keeps for this comparison).
"""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcts_jax import contact, evaluators, search, simulate
from mpc_jax import condensed, reference_solvers
from tests.test_planner import CONFIG, SETUP, roots, swing_count

REFERENCE = np.load(os.path.join(os.path.dirname(__file__), "data",
                                 "search_reference_trees.npz"))
# The fixture's rollout policy, and the default rollout buckets (the costs below are checked
# for the batches these make).
BEFORE = dataclasses.replace(CONFIG, rollout_max_swing_legs=4,
                             rollout_buckets=search.PlannerConfig().rollout_buckets)
# … and its solver: ρ adapted every 20 iterations (the MPC's setting until 2026-12-13).
REFERENCE_SETUP = dataclasses.replace(SETUP, solver=dataclasses.replace(SETUP.solver,
                                                                        adaptive_rho_interval=20))
# The evaluators and the solves the tests check them against, each compiled as one program:
# called eagerly, their loops and operations compile one by one (2-3x the time of one compile).
rollout_costs = jax.jit(simulate.rollout_costs, static_argnames=(
    "setup", "tree_dt", "swing_weight", "reference_swing_time", "solver", "shared"))
distinct = jax.jit(simulate.distinct)
complete = jax.jit(simulate.complete, static_argnames=("rollouts", "tree_dt", "rules",
                                                       "max_swing_legs"))


def categorical_completion(key, state, length, duration, rules, max_swing_legs=contact.NUM_LEGS):
    """``contact.random_completion`` as it drew until 2026-12-21 (the reference trees' draw):
    each step one categorical draw among the allowed contacts, from its own split key."""
    def step(state, key):
        mask = contact.policy_contacts(state, rules, max_swing_legs)
        drawn = jnp.asarray(contact.CONTACTS)[jax.random.categorical(
            key, jnp.where(mask, 0.0, -jnp.inf))]
        return contact.advance(state, drawn, duration), drawn

    return jax.lax.scan(step, state, jax.random.split(key, length))[1]


def scores_of(evaluator, *args):
    """``evaluator(*args)`` as one compiled program."""
    return jax.jit(evaluator)(*args)


CASES = {
    "rollouts": (dataclasses.replace(BEFORE, rollouts=6), None, None),
    "parallel": (dataclasses.replace(BEFORE, rollouts=6, parallel_expansions=2, capacity=80),
                 None, None),
    "hybrid": (dataclasses.replace(BEFORE, rollouts=4, value_mix=0.75), 2.0, swing_count),
    "value": (dataclasses.replace(BEFORE, rollouts=0), 2.0, swing_count),
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_evaluators_give_the_trees_of_the_search_before_the_split(name, monkeypatch):
    config, params, value_fn = CASES[name]
    params = None if params is None else jnp.float32(params)
    monkeypatch.setattr(contact, "random_completion", categorical_completion)
    evaluator = evaluators.for_planner(config, REFERENCE_SETUP, value_fn)
    # A program of its own (traced with the reference's draw, not the planner's cached one).
    result = jax.jit(lambda key, root, params: search._plan(
        key, root, params, config=config, setup=REFERENCE_SETUP, evaluator=evaluator))(
        jax.random.key(7), roots(1, seed=3)[0], params)
    tree = jax.tree.map(np.asarray, result.tree)
    for field in ("parent", "action", "visits", "completion"):
        np.testing.assert_array_equal(getattr(tree, field), REFERENCE[f"{name}.{field}"],
                                      err_msg=field)
    # Each distinct completion is now solved once (before: all M, in a batch of whole
    # children), so the rollouts share their batch with other QPs than before. The capped
    # 50-iteration solves depend on the batch through the shared scaling and ρ: the costs agree
    # to 4 % on the first-level nodes (whose capped solves are furthest from converged) and to
    # 0.1 % below; the trees, completions and plans exactly, with fewer QPs.
    rtol = 5e-2 if config.rollouts else 1e-4
    for field in ("node_cost", "rollout_cost", "value_cost", "completion_cost"):
        np.testing.assert_allclose(getattr(tree, field), REFERENCE[f"{name}.{field}"],
                                   rtol=rtol, err_msg=field)
    deep = tree.depth >= 2
    np.testing.assert_allclose(tree.node_cost[deep], REFERENCE[f"{name}.node_cost"][deep],
                               rtol=5e-3, err_msg="node_cost below the first level")
    np.testing.assert_array_equal(contact.contact_index(result.sequence),
                                  REFERENCE[f"{name}.sequence"])
    assert int(result.qps) <= int(REFERENCE[f"{name}.qps"])


def _sequences():
    """Four depth-2 nodes from root 3 (feasible paths) and a padding slot."""
    root = roots(1, seed=3)[0]
    first = np.flatnonzero(np.asarray(contact.feasible_contacts(root.timers, CONFIG.timing)))
    rows = []
    for a in first[:2]:
        state = contact.advance(root.timers, jnp.asarray(contact.CONTACTS[a]), CONFIG.tree_dt)
        for b in np.flatnonzero(np.asarray(contact.feasible_contacts(state, CONFIG.timing)))[:2]:
            rows.append([a, b, -1])
    rows.append(rows[0])
    return root, jnp.asarray(rows, jnp.int32), jnp.asarray([True] * 4 + [False])


def test_rollouts_score_each_node_by_its_own_completions():
    root, sequences, mask = _sequences()
    config = dataclasses.replace(CONFIG, rollouts=5, rollout_statistic="mean")
    scores = scores_of(evaluators.Rollouts(config, SETUP), None, jax.random.key(2), root,
                       sequences, mask)
    assert np.all(np.isinf(np.asarray(scores.cost)[~np.asarray(mask)]))
    completion = np.asarray(scores.completion)
    for k in range(4):
        # The cheapest completion keeps the node's path, and its cost is the independent
        # rollout cost of that sequence (exact QP: the shared-P model is of this batch, so the
        # check allows the shared-model error).
        np.testing.assert_array_equal(completion[k, :2], np.asarray(sequences)[k, :2])
        alone = rollout_costs(root.problem, root.timers, jnp.asarray(completion[k:k + 1]),
                              jnp.ones(1), SETUP, config.tree_dt, config.swing_weight,
                              config.reference_swing_time)
        np.testing.assert_allclose(float(scores.completion_cost[k]), float(alone.total[0]),
                                   rtol=0.25)
        assert float(scores.completion_cost[k]) <= float(scores.cost[k]) + 1e-4
    assert int(scores.qps) <= sequences.shape[0] * config.rollouts


def test_distinct_finds_each_valid_sequence_once_with_its_count():
    """Against numpy's unique rows, ids in lexicographic order: horizons up to 17 (the rows'
    sort keys pack eight columns each: 8, 9 and 16 are the keys' edges) and all 16 contact
    indices. 60 rows a call, of which a random number take part (one compile a horizon)."""
    rng = np.random.default_rng(0)
    for trial in range(15):
        horizon, used = (1, 8, 9, 16, 17)[trial % 5], int(rng.integers(1, 60))
        high = 3 if trial % 2 else contact.NUM_CONTACTS
        sequences = rng.integers(0, high, (60, horizon)).astype(np.int32)
        sequences[rng.integers(0, used, used // 2)] = sequences[0]       # repeats
        valid = (rng.random(60) < 0.7) & (np.arange(60) < used)
        found = jax.tree.map(np.asarray, distinct(jnp.asarray(sequences), jnp.asarray(valid)))
        expected, counts = np.unique(sequences[valid], axis=0, return_counts=True)
        count = int(found.count)
        assert count == len(expected)
        representatives = sequences[found.first[:count]]
        np.testing.assert_array_equal(representatives.reshape(count, horizon), expected)
        # every valid row maps to its own sequence, and each weight counts its valid rows
        np.testing.assert_array_equal(sequences[found.first[found.index]][valid],
                                      sequences[valid])
        weights = {tuple(r): w for r, w in zip(representatives, found.weight[:count], strict=True)}
        assert [weights[tuple(r)] for r in expected] == list(counts)
        assert np.all(found.weight[count:] == 0)


def test_rollouts_solve_each_distinct_completion_once_and_score_as_all_of_them():
    """Depth-2 nodes of a depth-3 tree draw one random step: their 16 rollouts repeat. The
    evaluator solves each distinct completion once, yet scores every node as the mean and
    minimum over all 16 solved one by one (converged solves: the two batches differ)."""
    root, sequences, mask = _sequences()
    config = dataclasses.replace(CONFIG, rollouts=16, rollout_statistic="mean",
                                 rollout_max_iter=4000, rollout_buckets=(32,))
    setup = dataclasses.replace(SETUP, solver=dataclasses.replace(SETUP.solver, eps_abs=1e-5,
                                                                  eps_rel=1e-5))
    key = jax.random.key(2)
    scores = scores_of(evaluators.Rollouts(config, setup), None, key, root, sequences, mask)
    live = sequences[:4]                            # the packed real nodes (a bucket of 4)
    depths = evaluators.node_depths(live)
    states = jax.vmap(lambda s: evaluators.node_state(root.timers, s, config.tree_dt))(live)
    every = complete(key, live, depths - 1, live[:, 1], states, config.rollouts,
                     config.tree_dt, config.timing, config.rollout_max_swing_legs)
    rows = every.reshape(-1, config.depth)
    each = rollout_costs(root.problem, root.timers, rows, jnp.ones(rows.shape[0]), setup,
                         config.tree_dt, config.swing_weight, config.reference_swing_time,
                         dataclasses.replace(setup.solver, max_iter=4000))
    totals = np.asarray(each.total).reshape(4, config.rollouts)
    np.testing.assert_allclose(np.asarray(scores.cost)[:4], totals.mean(1), rtol=1e-3)
    np.testing.assert_allclose(np.asarray(scores.completion_cost)[:4], totals.min(1), rtol=1e-3)
    distinct = len({tuple(r) for r in np.asarray(rows)})
    assert distinct < 4 * config.rollouts // 2
    assert distinct <= int(scores.qps) < 4 * config.rollouts


def test_exact_rollouts_cost_what_osqp_gives_each_completions_own_qp():
    """With ``rollout_model='exact'`` every rollout is its own condensed QP (its feet at their
    footholds): a node's cheapest rollout costs OSQP's optimum of that completion's QP plus its
    swing-time cost, with no shared-model error. The shared model of the same batch is off."""
    root, sequences, mask = _sequences()
    config = dataclasses.replace(CONFIG, rollouts=6, rollout_max_iter=4000,
                                 rollout_model="exact")
    setup = dataclasses.replace(SETUP, solver=dataclasses.replace(SETUP.solver, eps_abs=1e-6,
                                                                  eps_rel=1e-6))
    scores = scores_of(evaluators.Rollouts(config, setup), None, jax.random.key(2), root,
                       sequences, mask)
    shared = scores_of(evaluators.Rollouts(dataclasses.replace(config, rollout_model="shared"),
                                           setup), None, jax.random.key(2), root, sequences, mask)
    completions = np.asarray(scores.completion)[:4]
    np.testing.assert_array_equal(completions, np.asarray(shared.completion)[:4])
    schedules = contact.to_schedule(jnp.asarray(contact.CONTACTS)[completions], config.tree_dt,
                                    setup.mpc.dt)
    expected = []
    for k in range(4):
        qp = condensed.build_qp(root.problem, schedules[k], setup.robot, setup.mpc)
        reference = reference_solvers.osqp_solve(qp.P, qp.q, qp.A, qp.l, qp.u, eps_abs=1e-9,
                                                 eps_rel=1e-9, max_iter=100000)
        swing = simulate.swing_time_cost(jnp.asarray(completions[k]), root.timers,
                                         config.tree_dt, config.swing_weight,
                                         config.reference_swing_time)
        expected.append(float(qp.cost(jnp.asarray(reference.x, jnp.float32))) + float(swing))
    np.testing.assert_allclose(np.asarray(scores.completion_cost)[:4], expected, rtol=1e-4)
    assert np.max(np.abs(np.asarray(shared.completion_cost)[:4] / np.asarray(expected) - 1)) > 1e-4
    with pytest.raises(ValueError, match="rollout_model"):
        dataclasses.replace(config, rollout_model="mean_feet")


def test_value_only_and_hybrid_mix_are_the_analytic_ones():
    root, sequences, mask = _sequences()
    config = dataclasses.replace(CONFIG, rollouts=5, rollout_statistic="mean", value_mix=0.6)
    key, params = jax.random.key(2), jnp.float32(3.0)
    alone = scores_of(evaluators.ValueOnly(swing_count), params, key, root, sequences, mask)
    rolled = scores_of(evaluators.Rollouts(config, SETUP), None, key, root, sequences, mask)
    hybrid = scores_of(evaluators.for_planner(config, SETUP, swing_count), params, key, root,
                       sequences, mask)
    live = np.asarray(mask)
    swings = [sum(int((~contact.CONTACTS[k]).sum()) for k in row if k >= 0)
              for row in np.asarray(sequences)]
    np.testing.assert_allclose(np.asarray(alone.cost)[live], 3.0 * np.array(swings)[live])
    assert int(alone.qps) == 0 and np.all(np.isnan(np.asarray(alone.rollout_cost)))
    np.testing.assert_allclose(np.asarray(hybrid.cost)[live],
                               0.6 * np.asarray(rolled.cost)[live]
                               + 0.4 * np.asarray(alone.cost)[live], rtol=1e-6)
    np.testing.assert_array_equal(hybrid.completion, rolled.completion)
    # Without rollouts a node's completion holds its last contact to the horizon.
    np.testing.assert_array_equal(np.asarray(alone.completion)[:, 2],
                                  np.asarray(sequences)[:, 1])


def test_the_planner_config_picks_the_evaluator():
    assert isinstance(evaluators.for_planner(CONFIG, SETUP), evaluators.Rollouts)
    vf = dataclasses.replace(CONFIG, rollouts=0)
    assert isinstance(evaluators.for_planner(vf, SETUP, swing_count), evaluators.ValueOnly)
    assert isinstance(evaluators.for_planner(CONFIG, SETUP, swing_count), evaluators.Hybrid)
    assert evaluators.late_for_planner(CONFIG, swing_count) == evaluators.ValueOnly(swing_count)
    assert evaluators.late_for_planner(CONFIG) is None
    with pytest.raises(ValueError, match="rollouts ≥ 1"):
        evaluators.for_planner(vf, SETUP)
