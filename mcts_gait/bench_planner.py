"""``mcts-gait bench planner``: plan times of the MCTS gait planner (compile excluded).

The planners of the paper: (a) vanilla, tree dt 0.08 s, M = 120, horizon 0.64 s; (b) M = 5;
(c) hybrid, M = 5 + the trained value function (the shipped one, or ``--checkpoint``); (d) the
value function alone; (e) the action policy (with ``--policy CHECKPOINT``); each from a robot
trotting at 0.3 m/s and from one just pushed sideways (+0.6 m/s, the velocity a 150 N, 100 ms
push gives the robot). Per case: median and p95 plan time, expansions, nodes and QPs per plan,
compile time, QPs per expansion (the distinct rollouts solved, bucket padding included), the
value function's time (its latency per expansion of 16 nodes and per node), then the same search
under the control loop's 80 ms budget (hybrid: the value function alone in the budget's second
half) with the fraction of nodes scored by rollouts there (the paper: 39 % at M = 5).

Each case compiles its programs at its first call (its ``compile_s``), one case after
another. With ``compile_first`` (``bench planner`` on a GPU, where one planner takes a minute or
more to compile on the host) the long compiles of every case (:func:`compile_jobs`) run first,
in parallel threads, and ``compile_s`` is then what the first call still costs; ``bench all``
puts the same jobs into its one compile pass of every part.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from mcts_gait import VALUE_FUNCTION
from mcts_gait.bench_objective import planner_config
from mcts_gait.bench_qp import compile_all, jit_solve, median_time, walking_root
from mcts_jax import contact, deadline, evaluators, exhaustive, policy, search, simulate, value
from mpc_jax.mpc import MPCSetup
from train.train import load_for_planner

PUSH_VELOCITY = 0.6


def cases(config: search.PlannerConfig, parallel: tuple[int, ...] = (1,)):
    """(name, planner config, network: None, 'vf' or 'ap') of the benchmarked planners: vanilla
    (one case per number K of parallel expansions), M = 5, hybrid, VF alone, AP."""
    vanilla = [(f"a vanilla M=120{f' K={k}' if k > 1 else ''}", dataclasses.replace(
        config, rollouts=120, parallel_expansions=k,
        capacity=max(config.capacity, 1 + 16 * k)), None) for k in parallel]
    return vanilla + [("b M=5", dataclasses.replace(config, rollouts=5), None),
                      ("c hybrid M=5 + VF", dataclasses.replace(config, rollouts=5), "vf"),
                      ("d VF only", dataclasses.replace(config, rollouts=0), "vf"),
                      ("e AP", config, "ap")]


def _optimality_setup(setup: MPCSetup) -> MPCSetup:
    """The MPC of the exhaustive check: horizon 0.24 s (six MPC steps, three tree steps)."""
    return dataclasses.replace(setup, mpc=dataclasses.replace(setup.mpc, horizon=6))


def _optimality_config(k: int) -> search.PlannerConfig:
    return search.PlannerConfig(horizon=0.24, rollouts=120, parallel_expansions=k,
                                capacity=1024)


def optimality(setup: MPCSetup, parallel: tuple[int, ...], count: int = 20) -> list[dict]:
    """The exhaustive-enumeration check of the tests (depth 3, M = 120, 20 seeded roots) for
    each K of parallel expansions."""
    small = _optimality_setup(setup)
    rng = np.random.default_rng(0)
    roots = [exhaustive.random_root(rng, small) for _ in range(count)]
    rows = []
    for k in parallel:
        row = {"parallel_expansions": k,
               **exhaustive.optimality(roots, _optimality_config(k), small)}
        rows.append(row)
        print(f"optimality K={k}: {row['good']}/{row['roots']} good (within 5 %: "
              f"{row['within_5_percent']}, best 5 %: {row['in_best_5_percent']}), cost/optimum "
              f"median {row['cost_over_optimum_median']:.3f} max "
              f"{row['cost_over_optimum_max']:.2f}", flush=True)
    return rows


def compile_jobs(config: search.PlannerConfig, setup: MPCSetup, which: tuple[str, ...],
                 parallel: tuple[int, ...], networks: dict, with_optimality: bool) -> list:
    """The long compiles of :func:`run` as jobs of ``bench_qp.compile_in_parallel``: for each
    case of ``which`` (but the AP's) its ``plan`` and the budgeted search's loop with each of
    its evaluators (which the step breakdown runs too), and the exhaustive check's plans. The
    roots of a setup share their shapes, so the walking root stands for both."""
    problem, timers = walking_root(setup)
    root = search.Root(problem, timers)
    prepared = jax.eval_shape(functools.partial(search.with_prediction, setup=setup), root)
    key = jax.random.key(0)
    counter = jax.ShapeDtypeStruct((), jnp.int32)             # max_steps and the ticket
    jobs = []
    for name, case_config, kind in cases(config, parallel):
        if name[0] not in which or kind == "ap":
            continue
        value_fn, params = networks[kind] if kind == "vf" else (None, None)
        evaluator = evaluators.for_planner(case_config, setup, value_fn)
        late = evaluators.late_for_planner(case_config, value_fn)
        jobs.append((search._plan_jit, (key, root, params),
                     {"config": case_config, "setup": setup, "evaluator": evaluator}))
        state = jax.eval_shape(functools.partial(search._start, config=case_config), key, root)
        for phase in (evaluator,) if late is None else (evaluator, late):
            jobs.append((search._search_jit, (state, prepared, params, counter, counter),
                         {"config": case_config, "evaluator": phase}))
    if with_optimality:
        small = _optimality_setup(setup)
        small_root = exhaustive.random_root(np.random.default_rng(0), small)
        jobs += [(search._plan_jit, (key, small_root, None), {
            "config": _optimality_config(k), "setup": small,
            "evaluator": evaluators.for_planner(_optimality_config(k), small)})
            for k in parallel]
    return jobs


def _value_seconds(value_fn, params, features: int, repeats: int) -> float:
    x = jnp.zeros((contact.NUM_CONTACTS, features))
    fn = jax.jit(value_fn)
    jax.block_until_ready(fn(params, x))
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(params, x))
    return (time.perf_counter() - start) / repeats


def _policy_case(name: str, config: search.PlannerConfig, setup: MPCSetup, root: search.Root,
                 repeats: int, network) -> dict:
    policy_fn, params = network
    start = time.perf_counter()
    jax.block_until_ready(policy.plan(jax.random.key(0), root, params, config=config,
                                      setup=setup, policy_fn=policy_fn))
    compile_time = time.perf_counter() - start
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(policy.plan(jax.random.key(i + 1), root, params, config=config,
                                          setup=setup, policy_fn=policy_fn))
        times.append(time.perf_counter() - start)
    median = 1e3 * float(np.median(times))
    return {"case": name, "rollouts": 0, "network": "ap", "plan_ms_median": median,
            "plan_ms_p95": 1e3 * float(np.percentile(times, 95)), "compile_s": compile_time,
            "expansions_median": float(config.depth), "nodes_median": float(config.depth),
            "qps_median": 0.0, "converged_fraction": 1.0, "qps_per_expansion": 0.0,
            "value_ms_per_plan": median, "value_ms_per_expansion": median / config.depth,
            "value_us_per_node": 1e3 * median / config.depth, "budget_s": None,
            "budget_ms_median": median,
            "budget_ms_p95": 1e3 * float(np.percentile(times, 95)),
            "budget_converged_fraction": 1.0, "budget_expansions_median": float(config.depth),
            "budget_rollout_node_fraction": 0.0}


def step_breakdown(config: search.PlannerConfig, setup: MPCSetup, root: search.Root,
                   evaluator: evaluators.Evaluator, repeats: int) -> dict:
    """Where the time of a search step goes (a rollout planner; K = parallel_expansions).

    One plan (key 1) runs once as one call (``plan``) and once one step per call (the budgeted
    search's compiled program, no deadline): its steps, the mean time of a step inside the
    plan's call and the median in a call of its own (the difference is what a host round trip
    per step costs). Then each part of a step is timed as a function of its own: the K
    selections (LCB descents with virtual loss, on the tree halfway through), and the QP build
    and solve of every batch size the steps solved (the tree's cheapest completions as rows),
    averaged over the steps. The rest of a step is drawing the completions, finding the
    distinct ones, writing the nodes and backpropagating.
    """
    key = jax.random.key(1)
    plan_s = median_time(functools.partial(search.plan, config=config, setup=setup,
                                           evaluator=evaluator), key, root, None,
                         repeats=repeats)
    step_seconds, sizes, trees = [], [], []
    root = search._with_prediction_jit(root, setup=setup)      # as plan_with_budget's steps
    with deadline.DEADLINES.until(math.inf) as ticket:
        state = search._start_jit(key, root, config=config)
        while int(state.status) == search.Status.RUNNING:
            start = time.perf_counter()
            after = jax.block_until_ready(search._search_jit(
                state, root, None, jnp.asarray(1, jnp.int32), jnp.asarray(ticket, jnp.int32),
                config=config, evaluator=evaluator))
            step_seconds.append(time.perf_counter() - start)
            sizes.append(int(after.qps) - int(state.qps))
            trees.append(state.tree)
            state = after
    steps = len(step_seconds)
    tree = trees[steps // 2]
    select = jax.jit(lambda tree: search.select_many(tree, config.parallel_expansions,
                                                     config.exploration, config.virtual_loss))
    select_s = median_time(select, tree, repeats=repeats)
    completions = state.tree.completion[1:int(state.tree.node_count)]
    shared = config.rollout_model == "shared"
    build = jax.jit(lambda rows, weights: simulate.rollout_qps(
        root.problem, rows, weights, setup, config.tree_dt, shared))
    solver = dataclasses.asdict(evaluators.rollout_solver(config, setup))
    solve = jit_solve(solver)
    inputs = {size: (completions[jnp.arange(size) % completions.shape[0]],
                     jnp.ones(size, jnp.float32)) for size in sorted(set(sizes) - {0})}
    compile_all([job for rows, weights in inputs.values()
                 for job in ((build, (rows, weights)),
                             (solve, (jax.eval_shape(build, rows, weights),)))])
    per_size = {}
    for size, (rows, weights) in inputs.items():
        per_size[size] = {"steps": sizes.count(size),
                          "build_ms": 1e3 * median_time(build, rows, weights, repeats=repeats),
                          "solve_ms": 1e3 * median_time(solve, build(rows, weights),
                                                        repeats=repeats)}
    mean = {part: sum(row["steps"] * row[part] for row in per_size.values()) / max(steps, 1)
            for part in ("build_ms", "solve_ms")}
    in_plan = 1e3 * plan_s / max(steps, 1)
    return {"steps": steps, "expansions": int(state.expansions), "qps": int(state.qps),
            "plan_ms": 1e3 * plan_s, "step_ms_in_plan": in_plan,
            "step_ms_own_call": 1e3 * float(np.median(step_seconds)),
            "qps_per_step": int(state.qps) / max(steps, 1), "select_ms": 1e3 * select_s,
            **mean, "rest_ms": in_plan - 1e3 * select_s - mean["build_ms"] - mean["solve_ms"],
            "batch_sizes": {str(size): row for size, row in per_size.items()}}


def print_breakdown(row: dict) -> None:
    step = row["step_ms_in_plan"]
    sizes = ", ".join(f"{size} × {part['steps']}" for size, part in row["batch_sizes"].items())
    print(f"  a step, mean of {row['steps']} ({row['plan_ms']:.1f} ms a plan): {step:.2f} ms in "
          f"the plan's call ({row['step_ms_own_call']:.2f} ms median in a call of its own) = "
          f"selection {row['select_ms']:.2f} + QP build {row['build_ms']:.2f} + QP solve "
          f"{row['solve_ms']:.2f} + the rest {row['rest_ms']:.2f} ms "
          f"({100 * row['rest_ms'] / step:.0f} %); QP batches {sizes}", flush=True)


def run_case(name: str, config: search.PlannerConfig, kind: str | None, setup: MPCSetup,
             root: search.Root, repeats: int, budget: float, network=None,
             breakdown: bool = False) -> dict:
    """The figures of one planner from one root (``network``: (function, params) of the VF or
    the AP for ``kind`` 'vf' / 'ap'; ``breakdown``: also :func:`step_breakdown`, for the
    rollout planners)."""
    if kind == "ap":
        return _policy_case(name, config, setup, root, repeats, network)
    value_fn, params = network if kind == "vf" else (None, None)
    use_value = kind == "vf"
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
    per_expansion = _value_seconds(value_fn, params, value.feature_size(config.depth), 20) \
        if use_value else 0.0
    value_time = per_expansion * expansions.mean()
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
        "case": name, "rollouts": config.rollouts, "network": kind,
        "plan_ms_median": 1e3 * median, "plan_ms_p95": 1e3 * float(np.percentile(times, 95)),
        "compile_s": compile_time,
        "expansions_median": float(np.median(expansions)),
        "nodes_median": float(np.median([int(r.nodes) for r in results])),
        "qps_median": float(np.median([int(r.qps) for r in results])),
        "converged_fraction": float(np.mean([int(r.status) == search.Status.CONVERGED
                                             for r in results])),
        "qps_per_expansion": float(np.median([int(r.qps) / max(int(r.expansions), 1)
                                              for r in results])),
        "value_ms_per_plan": 1e3 * value_time, "value_ms_per_expansion": 1e3 * per_expansion,
        "value_us_per_node": 1e6 * per_expansion / contact.NUM_CONTACTS,
        "budget_s": budget, "budget_ms_median": 1e3 * float(np.median(budget_times)),
        "budget_ms_p95": 1e3 * float(np.percentile(budget_times, 95)),
        "budget_converged_fraction": float(np.mean(np.array(budget_status)
                                                   == search.Status.CONVERGED)),
        "budget_expansions_median": float(np.median(budget_expansions)),
        "budget_rollout_node_fraction": float(np.mean(with_rollouts)),
    }
    if breakdown and kind is None:
        row["breakdown"] = step_breakdown(config, setup, root, evaluator, repeats)
    return row


def networks_for(which: tuple[str, ...], config: search.PlannerConfig,
                 value_checkpoint: str = VALUE_FUNCTION,
                 policy_checkpoint: str | None = None) -> dict:
    """The (function, params) of the networks the cases ``which`` need: 'vf' for c and d,
    'ap' for e."""
    networks = {}
    if {"c", "d"} & set(which):
        networks["vf"] = load_for_planner(value_checkpoint, "vf", config.depth)
    if "e" in which:
        networks["ap"] = load_for_planner(policy_checkpoint, "ap", config.depth)
    return networks


def run(repeats: int = 10, budget: float = 0.08, setup: MPCSetup | None = None,
        config: search.PlannerConfig | None = None, which: tuple[str, ...] = ("a", "b", "c"),
        roots: tuple[str, ...] = ("walking", "pushed"), parallel: tuple[int, ...] = (1,),
        with_optimality: bool = False, value_checkpoint: str = VALUE_FUNCTION,
        policy_checkpoint: str | None = None, breakdown: bool = False,
        compile_first: bool = False) -> dict:
    """Benchmarks the cases ``which`` (letters of :func:`cases`) from ``roots``; 'e' (AP) needs
    ``policy_checkpoint``; ``breakdown``: where a step's time goes, for the vanilla cases;
    ``compile_first``: the cases' long compiles first, in parallel (see the module doc).
    Returns the report (also printed as a table)."""
    setup = MPCSetup() if setup is None else setup
    config = search.PlannerConfig() if config is None else config
    if "e" in which and policy_checkpoint is None:
        raise ValueError("case e (the action policy) needs --policy CHECKPOINT")
    networks = networks_for(which, config, value_checkpoint, policy_checkpoint)
    device = jax.devices()[0]
    report = {"device": f"{device.platform}:{device.device_kind}", "jax": jax.__version__,
              "planner": dataclasses.asdict(config), "value_checkpoint": value_checkpoint,
              "policy_checkpoint": policy_checkpoint, "cases": []}
    print(f"device {report['device']}; tree dt {config.tree_dt} s, horizon {config.horizon} s, "
          f"c = {config.exploration}, budget {1e3 * budget:.0f} ms")
    if compile_first:
        jobs = compile_jobs(config, setup, which, parallel, networks, with_optimality)
        print(f"compiling {len(jobs)} planner programs in parallel …", flush=True)
        report["compile_first_s"] = compile_all(jobs)
        print(f"compiled in {report['compile_first_s']:.1f} s", flush=True)
    print(f"{'case':<20} {'root':<8} {'median ms':>9} {'p95 ms':>8} {'exp':>5} {'nodes':>6} "
          f"{'QPs':>7} {'conv':>5} {'compile s':>9} {'QP/exp':>7} {'VF ms':>6} "
          f"{'VF µs/node':>10} {'budget: ms p95':>14} {'conv':>5} {'exp':>4} {'QP nodes':>8}")
    for root_name in roots:
        problem, timers = walking_root(setup, PUSH_VELOCITY if root_name == "pushed" else 0.0)
        root = search.Root(problem, timers)
        for name, case_config, kind in cases(config, parallel):
            if name[0] not in which:
                continue
            print(f"{name:<20} {root_name:<8} … compiling and timing", flush=True)
            row = run_case(name, case_config, kind, setup, root, repeats, budget,
                           networks.get(kind), breakdown and name[0] == "a")
            row["root"] = root_name
            report["cases"].append(row)
            print(f"{name:<20} {root_name:<8} {row['plan_ms_median']:>9.1f} "
                  f"{row['plan_ms_p95']:>8.1f} {row['expansions_median']:>5.0f} "
                  f"{row['nodes_median']:>6.0f} {row['qps_median']:>7.0f} "
                  f"{row['converged_fraction']:>5.2f} {row['compile_s']:>9.1f} "
                  f"{row['qps_per_expansion']:>7.0f} {row['value_ms_per_plan']:>6.2f} "
                  f"{row['value_us_per_node']:>10.1f} "
                  f"{row['budget_ms_p95']:>14.1f} "
                  f"{row['budget_converged_fraction']:>5.2f} "
                  f"{row['budget_expansions_median']:>4.0f} "
                  f"{100 * row['budget_rollout_node_fraction']:>7.0f}%", flush=True)
            if "breakdown" in row:
                print_breakdown(row["breakdown"])
    if with_optimality:
        report["optimality"] = optimality(setup, parallel)
    return report


def main(args) -> None:
    setup = MPCSetup() if args.setup is None else args.setup
    report = run(repeats=args.repeats, budget=args.budget, setup=setup,
                 config=planner_config(args.set), which=tuple(args.cases), roots=tuple(args.roots),
                 parallel=tuple(args.parallel), with_optimality=args.optimality,
                 value_checkpoint=args.checkpoint or VALUE_FUNCTION,
                 policy_checkpoint=args.policy, breakdown=args.breakdown,
                 compile_first=jax.devices()[0].platform == "gpu")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.json}")
