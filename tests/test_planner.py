"""The MCTS planner: tree invariants, backpropagation, batching, the value hook, optimality."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcts_gait import bench_planner
from mcts_jax import contact, deadline, evaluators, search
from mcts_jax.exhaustive import feasible_sequences, optimality, random_root
from mcts_jax.tree import Tree
from mpc_jax.condensed import MPCConfig, WrenchPrediction, wrench_prediction
from mpc_jax.mpc import MPCSetup

SETUP = MPCSetup(mpc=MPCConfig(horizon=6))                  # 0.24 s: tree depth 3 at 0.08 s
# T_sw_r 0.32 s: the setting the evaluators' reference trees (tests/data) were recorded with.
# No rollout bucket below the full 16·M: one solve to compile instead of one a bucket, a third
# of a planner's compile time (the ladder is the speed of the CPU planner, not what these tests
# check; the evaluators' tests run the buckets).
CONFIG = search.PlannerConfig(horizon=0.24, rollouts=8, capacity=40, max_expansions=100,
                              reference_swing_time=0.32, rollout_buckets=())


def roots(count, seed=0):
    rng = np.random.default_rng(seed)
    return [random_root(rng, SETUP) for _ in range(count)]


def nodes(tree):
    return range(int(tree.node_count))


PARALLEL = dataclasses.replace(CONFIG, parallel_expansions=4, capacity=120)


def test_with_prediction_replaces_a_given_prediction_by_the_problems_own():
    root = roots(1, seed=3)[0]
    stale = root._replace(prediction=WrenchPrediction(jnp.zeros(72), jnp.zeros((72, 36))))
    got = search.with_prediction(stale, SETUP).prediction
    want = wrench_prediction(root.problem, SETUP.robot, SETUP.mpc)
    assert float(jnp.abs(want.response).max()) > 0
    np.testing.assert_array_equal(got.free, want.free)
    np.testing.assert_array_equal(got.response, want.response)


@pytest.mark.parametrize("config", [CONFIG, PARALLEL], ids=["K=1", "K=4"])
def test_every_node_respects_the_timing_rules_and_its_parent(config):
    for i, root in enumerate(roots(3)):
        result = search.plan(jax.random.key(i), root, config=config, setup=SETUP)
        tree = jax.tree.map(np.asarray, result.tree)
        assert result.status in (search.Status.CONVERGED, search.Status.CAPPED)
        for n in nodes(tree):
            if n == Tree.ROOT_INDEX:
                continue
            parent = int(tree.parent[n])
            parent_state = jax.tree.map(lambda a, p=parent: jnp.asarray(a[p]), tree.state)
            action = int(tree.action[n])
            assert contact.feasible_contacts(parent_state, CONFIG.timing)[action]
            child = contact.advance(parent_state, jnp.asarray(contact.CONTACTS[action]),
                                    CONFIG.tree_dt)
            np.testing.assert_allclose(tree.state.swing_time[n], child.swing_time, atol=1e-5)
            np.testing.assert_array_equal(tree.state.contact[n], child.contact)
            assert tree.depth[n] == tree.depth[parent] + 1
            assert tree.children[parent, action] == n
            assert list(tree.sequence[n, :tree.depth[n]]) == list(
                tree.sequence[parent, :tree.depth[parent]]) + [action]
        # The plan is a feasible complete sequence.
        state = root.timers
        for step in np.asarray(result.sequence):
            assert contact.feasible_contacts(state, CONFIG.timing)[
                int(contact.contact_index(jnp.asarray(step)))]
            state = contact.advance(state, jnp.asarray(step), CONFIG.tree_dt)


@pytest.mark.parametrize("config", [CONFIG, PARALLEL], ids=["K=1", "K=4"])
def test_backpropagated_means_equal_brute_force_recomputation(config):
    result = search.plan(jax.random.key(4), roots(1, seed=1)[0], config=config, setup=SETUP)
    tree = jax.tree.map(np.asarray, result.tree)
    count = int(tree.node_count)
    for n in range(count):
        subtree = [m for m in range(1, count) if _is_ancestor(tree, n, m)]
        assert tree.visits[n] == len(subtree)
        np.testing.assert_allclose(tree.cost_sum[n], tree.node_cost[subtree].sum(), rtol=1e-5)
    # A node's simulated cost is the mean of its rollouts (no value function here).
    simulated = np.arange(1, count)
    np.testing.assert_allclose(tree.node_cost[simulated], tree.rollout_cost[simulated])


def _is_ancestor(tree, ancestor, node):
    while node != Tree.NO_PARENT:
        if node == ancestor:
            return True
        node = int(tree.parent[node])
    return False


def test_parallel_expansions_cut_the_sequential_steps():
    """K = 4 expands distinct nodes per step (virtual loss): about K times fewer steps."""
    root = roots(1, seed=5)[0]
    one = search.plan(jax.random.key(0), root, config=dataclasses.replace(
        PARALLEL, parallel_expansions=1), setup=SETUP)
    four = search.plan(jax.random.key(0), root, config=PARALLEL, setup=SETUP)
    tree = jax.tree.map(np.asarray, four.tree)
    parents = tree.parent[1:int(tree.node_count)]
    assert len(np.unique(parents)) == int(four.expansions)      # no node expanded twice
    assert int(four.status) == search.Status.CONVERGED
    assert int(four.expansions) >= int(one.expansions) / 2


def test_tree_never_writes_past_its_capacity():
    capped = 0
    for i, root in enumerate(roots(4, seed=2)):
        result = search.plan(jax.random.key(i), root, config=CONFIG, setup=SETUP)
        assert int(result.nodes) <= CONFIG.capacity
        assert result.tree.parent.shape == (CONFIG.capacity,)
        assert int(jnp.max(result.tree.children)) < CONFIG.capacity
        capped += int(result.status) == search.Status.CAPPED
    assert capped > 0              # the capacity of 40 nodes stops some of these searches


def test_same_key_same_plan_and_batched_equals_per_root():
    """With the suite's planner, whose one-root program the file has compiled already. The
    batched program rounds differently in the last bits (vmapped reductions): a rollout's QP may
    stop at another check of the solver (eps 1e-3), so the trees' cost sums agree to 1 % (0.8 %
    at worst with the suite's XLA flags, 2026-12-20), the plans and the search exactly."""
    two = roots(2, seed=3)
    keys = jax.random.split(jax.random.key(7), 2)
    first = search.plan(keys[0], two[0], config=CONFIG, setup=SETUP)
    again = search.plan(keys[0], two[0], config=CONFIG, setup=SETUP)
    np.testing.assert_array_equal(first.sequence, again.sequence)
    np.testing.assert_array_equal(first.tree.cost_sum, again.tree.cost_sum)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *two)
    batched = jax.vmap(lambda k, r: search.plan(k, r, config=CONFIG, setup=SETUP))(
        keys, stacked)
    for i in range(2):
        single = search.plan(keys[i], two[i], config=CONFIG, setup=SETUP)
        np.testing.assert_array_equal(batched.sequence[i], single.sequence)
        assert int(batched.expansions[i]) == int(single.expansions)
        np.testing.assert_allclose(batched.tree.cost_sum[i], single.tree.cost_sum, rtol=1e-2)


def swing_count(params, features):
    """An analytic value function: params × the number of swing entries in the sequence."""
    return params * jnp.sum(features[:, 30:] == 0.0, axis=-1)


def target_indicator(target, features):
    """0 for nodes on the path of ``target`` (a sequence of contact indices), else 1."""
    sequence = features[:, 30:].reshape(features.shape[0], -1, 4)
    wanted = jnp.asarray(contact.CONTACTS, jnp.float32)[target]
    match = jnp.all((sequence == wanted[None]) | (sequence < 0), axis=(1, 2))
    return jnp.where(match, 0.0, 1.0)


def test_value_function_only_search_follows_the_value_function():
    vf_config = dataclasses.replace(CONFIG, rollouts=0, capacity=1024, max_expansions=256)
    for seed in range(3):
        root = roots(1, seed=10 + seed)[0]
        target = feasible_sequences(root.timers, vf_config)[-1]
        result = search.plan(jax.random.key(seed), root, jnp.asarray(target), config=vf_config,
                             setup=SETUP, evaluator=evaluators.ValueOnly(target_indicator))
        np.testing.assert_array_equal(contact.contact_index(result.sequence), target)
        assert int(result.status) == search.Status.CONVERGED
        assert int(result.qps) == 0


def test_hybrid_cost_mixes_rollouts_and_value():
    hybrid = dataclasses.replace(CONFIG, rollouts=4, value_mix=0.75)
    root = roots(1, seed=5)[0]
    result = search.plan(jax.random.key(1), root, jnp.float32(2.0), config=hybrid,
                         setup=SETUP, evaluator=evaluators.for_planner(hybrid, SETUP, swing_count))
    tree = jax.tree.map(np.asarray, result.tree)
    simulated = np.arange(1, int(tree.node_count))
    np.testing.assert_allclose(tree.node_cost[simulated],
                               0.75 * tree.rollout_cost[simulated]
                               + 0.25 * tree.value_cost[simulated], rtol=1e-5)
    swing_entries = [sum(int((~contact.CONTACTS[k]).sum()) for k in row if k >= 0)
                     for row in tree.sequence[simulated]]
    np.testing.assert_allclose(tree.value_cost[simulated], 2.0 * np.array(swing_entries))


def test_invalid_root_fails_with_a_finite_plan():
    root = roots(1, seed=6)[0]
    bad = root._replace(problem=root.problem._replace(state=root.problem.state.at[3].set(
        jnp.nan)))
    result = search.plan(jax.random.key(0), bad, config=CONFIG, setup=SETUP)
    assert int(result.status) == search.Status.FAILED
    assert int(result.expansions) == 0
    np.testing.assert_array_equal(result.sequence, np.broadcast_to(root.timers.contact, (3, 4)))


@pytest.mark.parametrize("field, value", [("swing_time", np.nan), ("stance_time", np.inf),
                                          ("swing_time", -0.08), ("stance_time", -1.0)])
def test_non_finite_or_negative_timers_fail_the_root(field, value):
    root = roots(1, seed=6)[0]
    leg = int(np.argmin(root.timers.contact)) if field == "swing_time" else int(
        np.argmax(root.timers.contact))
    timers = root.timers._replace(**{field: getattr(root.timers, field).at[leg].set(value)})
    result = search.plan(jax.random.key(0), root._replace(timers=timers), config=CONFIG,
                         setup=SETUP)
    assert int(result.status) == search.Status.FAILED and int(result.expansions) == 0


def test_root_of_the_wrong_shape_names_the_field():
    root = roots(1, seed=6)[0]
    three_legs = root._replace(timers=root.timers._replace(
        swing_time=root.timers.swing_time[:3]))
    with pytest.raises(ValueError, match=r"root.timers.swing_time must have shape \[\.\.\., 4\], "
                                         r"got \[3\]"):
        search.plan(jax.random.key(0), three_legs, config=CONFIG, setup=SETUP)
    short = root._replace(problem=root.problem._replace(reference=root.problem.reference[:3]))
    with pytest.raises(ValueError,
                       match=r"root.problem.reference must have shape \[\.\.\., 7, 12\]"):
        search.plan_with_budget(jax.random.key(0), short, config=CONFIG, setup=SETUP)


class TickingClock:
    """A clock that advances one second each time it is read."""

    def __init__(self):
        self.now = -1.0

    def __call__(self):
        self.now += 1.0
        return self.now


def test_budget_mode_stops_in_time_and_returns_a_plan():
    root = roots(1, seed=7)[0]
    nothing = search.plan_with_budget(jax.random.key(0), root, config=CONFIG, setup=SETUP,
                                      budget=0.0)
    assert int(nothing.status) == search.Status.CAPPED and int(nothing.expansions) == 0
    np.testing.assert_array_equal(nothing.sequence, np.broadcast_to(root.timers.contact, (3, 4)))
    full = search.plan_with_budget(jax.random.key(0), root, config=CONFIG, setup=SETUP,
                                   budget=1e3, clock=TickingClock())
    direct = search.plan(jax.random.key(0), root, config=CONFIG, setup=SETUP)
    np.testing.assert_array_equal(full.sequence, direct.sequence)
    assert int(full.expansions) == int(direct.expansions)
    # The clock is read at the start (0 s) and before each step (1, 2, 3 s): in 3.5 s two
    # steps fit, and the tree is the first two expansions of the whole search.
    two = search.plan_with_budget(jax.random.key(0), root, config=CONFIG, setup=SETUP,
                                  budget=3.5, clock=TickingClock())
    assert int(two.expansions) == 2 and int(two.status) == search.Status.CAPPED
    count = int(two.tree.node_count)
    for field in ("parent", "action"):
        np.testing.assert_array_equal(getattr(two.tree, field)[:count],
                                      getattr(direct.tree, field)[:count])


def test_budget_mode_with_parallel_expansions_runs_the_same_search_steps():
    """With K = 4 each budgeted search step is four expansions, as in ``plan``: a budget that
    never ends gives the same tree (an early budgeted loop that counted expansions instead of
    steps left the other selections of every step idle). ``bench planner --breakdown`` runs
    the same compiled search one step per call: same expansions and QPs as ``plan``, at most
    K expansions a step, and a time for each part of a step."""
    config = PARALLEL
    root = roots(1, seed=7)[0]
    evaluator = evaluators.Rollouts(config, SETUP)              # plan_with_budget's default
    full = search.plan_with_budget(jax.random.key(0), root, config=config, setup=SETUP,
                                   budget=1e3, clock=TickingClock())
    direct = search.plan(jax.random.key(0), root, config=config, setup=SETUP,
                         evaluator=evaluator)
    assert int(full.expansions) == int(direct.expansions)
    for field in ("parent", "action", "visits"):
        np.testing.assert_array_equal(getattr(full.tree, field), getattr(direct.tree, field))
    np.testing.assert_array_equal(full.sequence, direct.sequence)

    row = bench_planner.step_breakdown(config, SETUP, root, evaluator, repeats=1)
    other = search.plan(jax.random.key(1), root, config=config, setup=SETUP, evaluator=evaluator)
    assert row["expansions"] == int(other.expansions) and row["qps"] == int(other.qps)
    assert -(-row["expansions"] // 4) <= row["steps"] <= row["expansions"] + 1
    batches = row["batch_sizes"]
    assert sum(int(size) * part["steps"] for size, part in batches.items()) == row["qps"]
    assert sum(part["steps"] for part in batches.values()) <= row["steps"]
    for part in ("plan_ms", "step_ms_own_call", "select_ms", "build_ms", "solve_ms"):
        assert row[part] > 0, part
    assert row["step_ms_in_plan"] == pytest.approx(row["plan_ms"] / row["steps"])


def test_deadline_gate_starts_a_step_only_if_the_longest_step_so_far_still_fits():
    deadlines = deadline.Deadlines()
    times = iter([0.0, 1.0, 3.0, 3.5, 4.0])
    with deadlines.until(5.0, lambda: next(times)) as ticket:
        # steps of 1 s then 2 s: at 3.5 the longest (2 s) would end at 5.5, past the deadline
        assert [bool(deadlines.may_start(np.int32(ticket))) for _ in range(4)] == [
            True, True, True, False]
    assert not deadlines.may_start(np.int32(ticket))            # closed


def test_budget_mode_finishes_with_the_value_function_alone():
    hybrid = dataclasses.replace(CONFIG, rollouts=4, capacity=1024, max_expansions=256)
    root = roots(1, seed=9)[0]
    target = feasible_sequences(root.timers, hybrid)[-1]
    result = search.plan_with_budget(
        jax.random.key(0), root, jnp.asarray(target), config=hybrid, setup=SETUP,
        evaluator=evaluators.for_planner(hybrid, SETUP, target_indicator),
        late_evaluator=evaluators.late_for_planner(hybrid, target_indicator), budget=1e3,
        late_after=0.0, clock=TickingClock())     # no step in the first phase, 10³ in the second
    tree = jax.tree.map(np.asarray, result.tree)
    simulated = np.arange(1, int(tree.node_count))
    assert np.all(np.isnan(tree.rollout_cost[simulated]))      # no rollout was run
    np.testing.assert_array_equal(contact.contact_index(result.sequence), target)
    assert int(result.status) == search.Status.CONVERGED


def test_config_must_match_the_mpc():
    with pytest.raises(ValueError, match="must equal the MPC"):
        search.plan(jax.random.key(0), roots(1)[0], config=search.PlannerConfig(horizon=0.32),
                    setup=SETUP)
    with pytest.raises(ValueError, match="multiple of the tree step"):
        search.PlannerConfig(horizon=0.3)


def test_planner_is_near_optimal_against_exhaustive_search():
    """Paper's settings (dt 0.08 s, M = 120) on depth-3 trees: within 5 % of the optimum or in
    the best 5 % of all feasible sequences on at least 18 of 20 random roots. Two rollout
    buckets below the full 16·M instead of the default seven: fewer solves to compile (20 of
    20 roots good either way, 2026-12-19)."""
    config = search.PlannerConfig(horizon=0.24, rollouts=120, rollout_buckets=(64, 256))
    assert optimality(roots(20, seed=0), config, SETUP)["good"] >= 18


# The full-horizon M = 30 planners below: two rollout buckets below the full 16·M instead of
# the default five: fewer solves to compile, the same plan costs over the best trot to four
# digits at every root of these tests (2026-12-19).
OBJECTIVE_BUCKETS = (64, 192)


def test_best_rollout_plan_is_no_worse_than_the_best_trot_under_the_planner_objective():
    """The root cause of the planner losing to a trot (README, planner quality): the greedy
    mean-cost path pays for the random-completion bias; the cheapest scored sequence does not.
    From two mid-trot roots (paper's tree, M = 30: the planner the next test compiles) the plan
    is within 2 % of the best trot-like sequence under the exact objective (1.00–1.015 over
    seeds)."""
    from mcts_gait import bench_objective
    setup = MPCSetup()
    config = search.PlannerConfig(rollouts=30, final_plan="best_rollout",
                                  rollout_buckets=OBJECTIVE_BUCKETS)
    for seed, (name, root) in enumerate(bench_objective.roots(setup)[:3]):
        if seed == 0:
            continue                                                 # walking 0.12, 0.20
        row = bench_objective.compare(root, config, setup, seed)
        assert row["plan_over_best_trot"] <= 1.02, (name, row)


def test_the_rollout_policy_lets_the_search_find_the_trot_from_steady_walking_roots():
    """Root cause found in the planner-quality study (README): the paper's uniform completion
    over every allowed contact (three- and four-leg swings included) dominates a node's mean cost
    with hopeless tails, and the search lost to a trot under its own objective from steady
    walking (plan / best trot-like median 1.50 at M = 120). From two roots a closed-loop run
    logged (tests/data/steady_walk_roots.npz, 0.3 m/s without pushes), at M = 30, the default
    rollout policy (at most two legs in swing) plans within 15 % of the best trot-like sequence
    (exact QP + swing-time cost; 1.00–1.11 over seeds and roots); the uniform one is more than
    30 % worse (1.47–1.82)."""
    from mcts_gait import bench_objective
    setup = MPCSetup()
    records = dict(np.load(os.path.join(os.path.dirname(__file__), "data",
                                        "steady_walk_roots.npz")))
    logged = bench_objective.roots_from_records(records, setup)
    config = search.PlannerConfig(rollouts=30, rollout_buckets=OBJECTIVE_BUCKETS)
    assert config.rollout_max_swing_legs == 2
    for seed, (name, root) in enumerate(logged):
        row = bench_objective.compare(root, config, setup, seed)
        assert row["plan_over_best_trot"] <= 1.15, (name, row)
    uniform = dataclasses.replace(config, rollout_max_swing_legs=4)
    row = bench_objective.compare(logged[0][1], uniform, setup, 0)
    assert row["plan_over_best_trot"] > 1.3, row


def test_the_default_objective_prefers_the_swings_that_track_best_in_closed_loop():
    """Root cause found in the planner-quality study: with T_sw_r 0.32 s the swing-time term
    made the 0.32 s swings cheapest although P̃ (and the closed loop) prefer 0.24 s ones. Under
    the default objective the best trot-like schedule with 0.24 s swings must beat the best with
    0.32 s swings from mid-trot roots, as P̃ alone does."""
    from mcts_gait import bench_objective
    setup, config = MPCSetup(), search.PlannerConfig()
    default = f"{config.reference_swing_time:.2f}"
    for name, root in bench_objective.roots(setup)[1:3]:                 # walking 0.12, 0.20
        classes = bench_objective.swing_classes(root, config, setup,
                                                (0.32, config.reference_swing_time))
        assert classes["tracking"]["0.24"] < classes["tracking"]["0.32"], name
        assert classes["objective"][default]["0.24"] < classes["objective"][default]["0.32"], name
        assert classes["objective"]["0.32"]["0.32"] < classes["objective"]["0.32"]["0.24"], name
