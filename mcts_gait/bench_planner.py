"""``mcts-gait bench planner``: plan times of the MCTS gait planner (compile excluded).

Three configurations, as in the paper: (a) vanilla, tree dt 0.08 s, M = 120, horizon 0.64 s;
(b) M = 5; (c) hybrid, M = 5 + a 3 × 512 MLP value function (random weights: timing only); each
from a robot trotting at 0.3 m/s and from one just pushed sideways (+0.6 m/s, the velocity a
150 N, 100 ms push gives the robot). Per case: median and p95 plan time, expansions, nodes and QPs
per plan, compile time, and where the time goes (the rollouts' batched QP solves, the value
function, the rest of the search), then the same search under the control loop's 80 ms budget.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mcts_gait.bench_qp import median_time, walking_root
from mcts_jax import contact, evaluators, exhaustive, search, simulate, value
from mpc_jax.mpc import MPCSetup
from train.model import ValueNetwork, network_function

PUSH_VELOCITY = 0.6


def cases(config: search.PlannerConfig, parallel: tuple[int, ...] = (1,)):
    """(name, planner config, use the value network) of the benchmarked planners: vanilla
    (one case per number K of parallel expansions), M = 5 and hybrid."""
    vanilla = [(f"a vanilla M=120{f' K={k}' if k > 1 else ''}", dataclasses.replace(
        config, rollouts=120, parallel_expansions=k,
        capacity=max(config.capacity, 1 + 16 * k)), False) for k in parallel]
    return vanilla + [("b M=5", dataclasses.replace(config, rollouts=5), False),
                      ("c hybrid M=5 + MLP", dataclasses.replace(config, rollouts=5), True)]


def optimality(setup: MPCSetup, parallel: tuple[int, ...], count: int = 20) -> list[dict]:
    """The exhaustive-enumeration check of the tests (depth 3, M = 120, 20 seeded roots) for
    each K of parallel expansions."""
    small = dataclasses.replace(setup, mpc=dataclasses.replace(setup.mpc, horizon=6))
    rng = np.random.default_rng(0)
    roots = [exhaustive.random_root(rng, small) for _ in range(count)]
    rows = []
    for k in parallel:
        config = search.PlannerConfig(horizon=0.24, rollouts=120, parallel_expansions=k,
                                      capacity=1024)
        row = {"parallel_expansions": k, **exhaustive.optimality(roots, config, small)}
        rows.append(row)
        print(f"optimality K={k}: {row['good']}/{row['roots']} good (within 5 %: "
              f"{row['within_5_percent']}, best 5 %: {row['in_best_5_percent']}), cost/optimum "
              f"median {row['cost_over_optimum_median']:.3f} max "
              f"{row['cost_over_optimum_max']:.2f}", flush=True)
    return rows


def _rollout_seconds(root: search.Root, config: search.PlannerConfig, setup: MPCSetup,
                     children: int, repeats: int) -> float:
    """Median time of one expansion's rollouts for ``children`` simulated children."""
    batch = children * config.rollouts
    keys = jax.random.split(jax.random.key(0), batch)
    sequences = jax.vmap(lambda k: contact.contact_index(contact.random_completion(
        k, root.timers, config.depth, config.tree_dt, config.timing)))(keys)
    solver = dataclasses.replace(setup.solver, max_iter=config.rollout_max_iter)
    fn = jax.jit(lambda r, s: simulate.rollout_costs(
        r.problem, r.timers, s, jnp.ones(batch), setup, config.tree_dt, config.swing_weight,
        config.reference_swing_time, solver).total)
    return median_time(fn, root, sequences, repeats=repeats)


def _value_seconds(value_fn, params, features: int, repeats: int) -> float:
    x = jnp.zeros((contact.NUM_CONTACTS, features))
    fn = jax.jit(value_fn)
    jax.block_until_ready(fn(params, x))
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(params, x))
    return (time.perf_counter() - start) / repeats


def run_case(name: str, config: search.PlannerConfig, use_value: bool, setup: MPCSetup,
             root: search.Root, repeats: int, budget: float) -> dict:
    value_fn = params = None
    if use_value:
        network = ValueNetwork(value.feature_size(config.depth), rngs=nnx.Rngs(0))
        value_fn, params = network_function(network)
    evaluator = evaluators.for_planner(config, setup, value_fn)
    late = evaluators.late_for_planner(config, value_fn)
    start = time.perf_counter()
    jax.block_until_ready(search.plan(jax.random.key(0), root, params, config=config,
                                      setup=setup, evaluator=evaluator))
    compile_time = time.perf_counter() - start
    times, results = [], []
    for i in range(repeats):
        start = time.perf_counter()
        result = jax.block_until_ready(search.plan(jax.random.key(i + 1), root, params,
                                                   config=config, setup=setup,
                                                   evaluator=evaluator))
        times.append(time.perf_counter() - start)
        results.append(jax.tree.map(np.asarray, result))
    expansions = np.array([int(r.expansions) for r in results])
    # Where the time goes: the rollouts of each expansion, by its bucket of simulated children.
    buckets = sorted(set(config.child_buckets) | {contact.NUM_CONTACTS})
    counts = np.concatenate([(r.tree.children[r.tree.expanded] >= 0).sum(1) for r in results])
    per_bucket = {b: _rollout_seconds(root, config, setup, b, max(3, repeats // 2))
                  for b in buckets} if config.rollouts else {}
    rollout_time = sum(per_bucket[buckets[np.searchsorted(buckets, k)]] for k in counts) / len(
        results) if config.rollouts else 0.0
    value_time = (_value_seconds(value_fn, params, value.feature_size(config.depth), 20)
                  * expansions.mean()) if use_value else 0.0
    # The control loop's budgeted search (compiling both of its phases first).
    for fraction in (0.0, 1.0):
        search.plan_with_budget(jax.random.key(0), root, params, config=config, setup=setup,
                                evaluator=evaluator, late_evaluator=late, budget=1e3,
                                late_after=fraction)
    budget_times, budget_status, budget_expansions, with_rollouts = [], [], [], []
    for i in range(repeats):
        start = time.perf_counter()
        result = search.plan_with_budget(jax.random.key(i + 1), root, params, config=config,
                                         setup=setup, evaluator=evaluator, late_evaluator=late,
                                         budget=budget)
        jax.block_until_ready(result)
        budget_times.append(time.perf_counter() - start)
        budget_status.append(int(result.status))
        budget_expansions.append(int(result.expansions))
        simulated = np.asarray(result.tree.rollout_cost)[1:int(result.nodes)]
        with_rollouts.append(float(np.mean(~np.isnan(simulated))) if simulated.size else 0.0)
    median = float(np.median(times))
    row = {
        "case": name, "rollouts": config.rollouts, "value_function": use_value,
        "plan_ms_median": 1e3 * median, "plan_ms_p95": 1e3 * float(np.percentile(times, 95)),
        "compile_s": compile_time,
        "expansions_median": float(np.median(expansions)),
        "nodes_median": float(np.median([int(r.nodes) for r in results])),
        "qps_median": float(np.median([int(r.qps) for r in results])),
        "converged_fraction": float(np.mean([int(r.status) == search.Status.CONVERGED
                                             for r in results])),
        "rollouts_ms_per_plan": 1e3 * rollout_time, "value_ms_per_plan": 1e3 * value_time,
        "other_ms_per_plan": 1e3 * max(float(np.mean(times)) - rollout_time - value_time, 0.0),
        "rollout_ms_by_bucket": {str(b): 1e3 * t for b, t in per_bucket.items()},
        "budget_s": budget, "budget_ms_median": 1e3 * float(np.median(budget_times)),
        "budget_ms_p95": 1e3 * float(np.percentile(budget_times, 95)),
        "budget_converged_fraction": float(np.mean(np.array(budget_status)
                                                   == search.Status.CONVERGED)),
        "budget_expansions_median": float(np.median(budget_expansions)),
        "budget_rollout_node_fraction": float(np.mean(with_rollouts)),
    }
    return row


def run(repeats: int = 10, budget: float = 0.08, setup: MPCSetup | None = None,
        config: search.PlannerConfig | None = None, which: tuple[str, ...] = ("a", "b", "c"),
        roots: tuple[str, ...] = ("walking", "pushed"), parallel: tuple[int, ...] = (1,),
        with_optimality: bool = False) -> dict:
    setup = MPCSetup() if setup is None else setup
    config = search.PlannerConfig() if config is None else config
    device = jax.devices()[0]
    report = {"device": f"{device.platform}:{device.device_kind}", "jax": jax.__version__,
              "planner": dataclasses.asdict(config), "cases": []}
    print(f"device {report['device']}; tree dt {config.tree_dt} s, horizon {config.horizon} s, "
          f"c = {config.exploration}, budget {1e3 * budget:.0f} ms")
    print(f"{'case':<20} {'root':<8} {'median ms':>9} {'p95 ms':>8} {'exp':>5} {'nodes':>6} "
          f"{'QPs':>7} {'conv':>5} {'compile s':>9} {'QP ms':>7} {'VF ms':>6} {'rest ms':>7} "
          f"{'budget: ms p95':>14} {'conv':>5} {'exp':>4} {'QP nodes':>8}")
    for root_name in roots:
        problem, timers = walking_root(setup, PUSH_VELOCITY if root_name == "pushed" else 0.0)
        root = search.Root(problem, timers)
        for name, case_config, use_value in cases(config, parallel):
            if name[0] not in which:
                continue
            print(f"{name:<20} {root_name:<8} … compiling and timing", flush=True)
            row = run_case(name, case_config, use_value, setup, root, repeats, budget)
            row["root"] = root_name
            report["cases"].append(row)
            print(f"{name:<20} {root_name:<8} {row['plan_ms_median']:>9.1f} "
                  f"{row['plan_ms_p95']:>8.1f} {row['expansions_median']:>5.0f} "
                  f"{row['nodes_median']:>6.0f} {row['qps_median']:>7.0f} "
                  f"{row['converged_fraction']:>5.2f} {row['compile_s']:>9.1f} "
                  f"{row['rollouts_ms_per_plan']:>7.1f} {row['value_ms_per_plan']:>6.2f} "
                  f"{row['other_ms_per_plan']:>7.1f} {row['budget_ms_p95']:>14.1f} "
                  f"{row['budget_converged_fraction']:>5.2f} "
                  f"{row['budget_expansions_median']:>4.0f} "
                  f"{100 * row['budget_rollout_node_fraction']:>7.0f}%", flush=True)
    if with_optimality:
        report["optimality"] = optimality(setup, parallel)
    return report


def main(args) -> None:
    setup = MPCSetup() if args.setup is None else args.setup
    report = run(repeats=args.repeats, budget=args.budget, setup=setup,
                 which=tuple(args.cases), roots=tuple(args.roots),
                 parallel=tuple(args.parallel), with_optimality=args.optimality)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.json}")
