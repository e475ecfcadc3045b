"""``mcts-gait bench qp``: throughput of the batched MPC QP solver against OSQP, side by side.

The scenario is one MCTS expansion's worth of rollouts from a robot trotting at 0.3 m/s: B random
completions (uniform over the contacts allowed by the timing rules) of the paper's tree (dt 0.08 s,
horizon 0.64 s) → B condensed QPs of 192 forces and 320 rows sharing P and A. For each batch size:
our QPs/s and OSQP's on the same problems (the same settings, both cold; OSQP restarted from the
settings' ρ at every QP, and also as its workspace carries ρ over, see :func:`side_by_side`), the
ratios, the tracking-cost differences to OSQP, iterations, the error of the shared-P
approximation against the exact per-rollout QPs, and the throughput of those exact QPs (each its
own P, batched mode: ``planner.rollout_model: exact``). Then the control loop's single
warm-started MPC solve.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from mcts_gait import bench_profile
from mcts_jax import contact
from mpc_jax import admm, condensed, footholds, reference
from mpc_jax.mpc import MPCSetup, solve_mpc
from mpc_jax.reference_solvers import OSQPSolver

TREE_DT = 0.08


def walking_root(setup: MPCSetup, push_velocity: float = 0.0):
    """A robot trotting at 0.3 m/s mid-stride: (problem, contact state).

    ``push_velocity`` adds a lateral velocity [m/s] (a robot just pushed).
    """
    robot, config = setup.robot, setup.mpc
    state = jnp.array([0.0, 0.0, robot.standing_height, 0.3, push_velocity, 0.0,
                       0.02 * np.sign(push_velocity), 0.0, 0.0, 0.0, 0.0, 0.0])
    command = reference.Command.create(forward=0.3, height=robot.standing_height)
    ref = reference.reference_trajectory(state, command, config.horizon, config.dt)
    feet = footholds.nominal_feet(state, robot) + jnp.array([[0.04, 0, 0], [0, 0, 0.05],
                                                              [0, 0, 0.05], [0.04, 0, 0]])
    timers = contact.ContactState.create([True, False, False, True],
                                         swing_time=[0.0, 0.12, 0.12, 0.0],
                                         stance_time=[0.2, 0.0, 0.0, 0.2])
    problem = condensed.Problem(state, ref, timers.contact, feet)
    return problem, timers


def rollout_schedules(key, timers, count: int, setup: MPCSetup,
                      rules: contact.TimingRules | None = None):
    """[count, N, 4] MPC schedules of random completions of the tree from ``timers``."""
    rules = contact.TimingRules() if rules is None else rules
    depth = round(setup.mpc.horizon * setup.mpc.dt / TREE_DT)
    keys = jax.random.split(key, count)
    sequences = jax.vmap(lambda k: contact.random_completion(k, timers, depth, TREE_DT, rules))(
        keys)
    return contact.to_schedule(sequences, TREE_DT, setup.mpc.dt)


def rollout_qps(setup: MPCSetup, batch: int, seed: int = 0) -> condensed.QP:
    """One batch of rollout QPs (shared P and A) of random completions from the walking root."""
    problem, timers = walking_root(setup)
    schedules = rollout_schedules(jax.random.key(seed + batch), timers, batch, setup)
    return jit_build(setup)(problem, schedules)


@functools.cache
def jit_build(setup: MPCSetup):
    """``condensed.build_shared_qps`` (problem, schedules) → QPs of ``setup``, jitted; one
    function a setup, so a batch size's build compiles once in a process."""
    return jax.jit(lambda p, s: condensed.build_shared_qps(p, s, setup.robot, setup.mpc))


@functools.cache
def jit_build_exact(setup: MPCSetup):
    """``condensed.build_exact_qps`` (problem, schedules) → each rollout's own QP, jitted; one
    function a setup."""
    return jax.jit(lambda p, s: condensed.build_exact_qps(p, s, setup.robot, setup.mpc))


def jit_solve(settings: dict):
    """``admm.solve`` of a :class:`condensed.QP` with ``settings`` (a dict of
    ``admm.Settings``), jitted; one function for equal settings, so that the benchmarks of one
    process compile a solve of one shape once."""
    return _jit_solve(tuple(sorted(settings.items())))


@functools.cache
def _jit_solve(settings: tuple):
    return jax.jit(lambda qp: admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u, **dict(settings)))


def compile_in_parallel(jobs, done=None) -> list[tuple[object, float]]:
    """Compiles ``jobs``, a sequence of (jitted function, argument tuple) or (jitted function,
    argument tuple, static keyword arguments), in threads: XLA compiles outside the GIL, one
    thread a core, and a GPU's host takes up to a minute for one solve. Arguments may be
    arrays or ``jax.ShapeDtypeStruct``; a later call of the function with arguments of those
    shapes (and equal static keywords) uses the program compiled here, and a job that repeats
    an earlier one (the same function, argument shapes and dtypes, static keywords) is
    compiled once. ``done(job, seconds)``, if given, is called (in the compiling thread) as
    each distinct program is ready, e.g. to print the progress of a pass of many minutes.
    Returns one (compiled program or the exception that stopped it, seconds) a job, in
    order."""
    def signature(job):
        fn, args, *static = job
        leaves, tree = jax.tree.flatten(args)
        return id(fn), tree, tuple((np.shape(a), str(getattr(a, "dtype", type(a))))
                                   for a in leaves), tuple(sorted((static or [{}])[0].items()))

    def one(job):
        fn, args, *static = job
        start = time.perf_counter()
        try:
            program = fn.lower(*args, **(static or [{}])[0]).compile()
        except Exception as error:      # noqa: BLE001 - e.g. a precision the device lacks
            program = error
        seconds = time.perf_counter() - start
        if done is not None:
            done(job, seconds)
        return program, seconds

    jobs = list(jobs)
    first: dict = {}
    for job in jobs:
        first.setdefault(signature(job), job)
    # One thread a core: more only slow each other down (2-core CPU, 8 programs: 15 s with
    # 2 threads, 17 s with one, 20 s with 8).
    threads = max(1, min(len(first), os.cpu_count() or 1))
    with concurrent.futures.ThreadPoolExecutor(threads) as pool:
        results = dict(zip(first, pool.map(one, first.values()), strict=True))
    return [results[signature(job)] for job in jobs]


def compile_timed(jobs, done=None) -> tuple[float, list[tuple[object, float]]]:
    """:func:`compile_in_parallel` (``done`` as there), raising the first compile error: (the
    wall seconds, one (compiled program, seconds) a job)."""
    start = time.perf_counter()
    compiled = compile_in_parallel(jobs, done)
    for program, _ in compiled:
        if isinstance(program, Exception):
            raise program
    return time.perf_counter() - start, compiled


def compile_all(jobs) -> float:
    """:func:`compile_timed`'s wall seconds."""
    return compile_timed(jobs)[0]


def median_time(fn, *args, repeats: int) -> float:
    """Median wall time [s] of ``fn(*args)`` over ``repeats`` calls, after one warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _osqp_runner(qps, count: int, settings: admm.Settings, restart: bool = True):
    """OSQP on the first ``count`` QPs with the settings of ours (tolerances, ρ, σ, α, the ρ
    adaptation and its interval, the check interval) in one workspace, set up for the first
    (scaled, factorised) and updated to each (q, l, u): a function that solves them all and
    returns (seconds, costs P̃, iterations).

    ``restart``: each QP starts from ``settings.rho``, as ours do (one refactorisation per QP
    when the QP before adapted ρ away from it). Without it each starts from the ρ that the QP
    before ended with, OSQP's workspace as it stands: no refactorisation, but that ρ ends some
    QPs at OSQP's tolerance far from their optimum, and a QP's answer depends on the QPs solved
    before it."""
    P, A = np.asarray(qps.P, np.float64), admm.BlockDiagonal(np.asarray(qps.A.blocks))
    q, l, u = (np.asarray(a, np.float64) for a in (qps.q, qps.l, qps.u))
    solver = OSQPSolver(P, q[0], A, l[0], u[0], eps_abs=settings.eps_abs,
                        eps_rel=settings.eps_rel, max_iter=settings.max_iter, rho=settings.rho,
                        sigma=settings.sigma, alpha=settings.alpha,
                        adaptive_rho=settings.adaptive_rho,
                        adaptive_rho_interval=settings.adaptive_rho_interval,
                        check_termination=settings.check_termination)

    def solve_all():
        start = time.perf_counter()
        results = []
        for i in range(count):
            if restart:
                solver.set_rho(settings.rho)
            results.append(solver.solve(q[i], l[i], u[i]))
        elapsed = time.perf_counter() - start
        costs, iterations = [], []
        for i, result in enumerate(results):
            x = result.x if result.x is not None else np.zeros(q.shape[1])
            costs.append(0.5 * x @ P @ x + q[i] @ x + float(qps.constant[i]))
            iterations.append(result.iterations)
        return elapsed, np.array(costs), np.array(iterations)
    return solve_all


def side_by_side(solve, qps, osqp_count: int, settings: admm.Settings, repeats: int) -> dict:
    """Our solve of the batch ``qps`` and OSQP on its first ``osqp_count`` QPs, timed in turns
    (``repeats`` rounds of one solve of ours, then OSQP's restarted at every QP, then OSQP's
    carrying ρ over; one untimed solve of ours first), so that a shared machine's slow spells
    fall on all: the median of each, and the median and range of the rounds' ratios of QP/s.
    Also OSQP's costs and iterations. The ratio is against OSQP restarted, whose answers are as
    close to the optimum as ours; ``carried`` holds the figures of the workspace as it stands
    (:func:`_osqp_runner`)."""
    batch = qps.q.shape[0]
    runners = {"restarted": _osqp_runner(qps, osqp_count, settings),
               "carried": _osqp_runner(qps, osqp_count, settings, restart=False)}
    jax.block_until_ready(solve(qps))
    ours, theirs, last = [], {name: [] for name in runners}, {}
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(solve(qps))
        ours.append(time.perf_counter() - start)
        for name, runner in runners.items():
            elapsed, *last[name] = runner()
            theirs[name].append(elapsed)

    def figures(name):
        ratios = [batch / a / (osqp_count / b) for a, b in zip(ours, theirs[name], strict=True)]
        costs, iterations = last[name]
        return {"osqp_qps_per_s": osqp_count / np.median(theirs[name]),
                "ratio": float(np.median(ratios)), "ratio_range": [min(ratios), max(ratios)],
                "osqp_costs": costs, "osqp_iterations": iterations}
    return {"solve_s": float(np.median(ours))} | figures("restarted") | {
        "carried": figures("carried")}


def _osqp_figures(timed: dict, costs: np.ndarray) -> dict:
    """OSQP's rate, the ratio and our P̃ ``costs`` against OSQP's, of one of the OSQP runs of
    :func:`side_by_side` (``timed`` or its ``carried``)."""
    difference = np.abs(costs - timed["osqp_costs"]) / np.abs(timed["osqp_costs"])
    return {"osqp_qps_per_s": timed["osqp_qps_per_s"], "ratio": timed["ratio"],
            "ratio_range": timed["ratio_range"],
            "osqp_iterations_median": float(np.median(timed["osqp_iterations"])),
            "cost_difference_to_osqp_median": float(np.median(difference)),
            "cost_difference_to_osqp_max": float(np.max(difference))}


def _exact_costs(build_exact, solve, problem, schedules, repeats: int):
    """(P̃, status, median solve time [s]) of the exact per-rollout QPs of the given schedules
    (each its own P: batched mode, what ``planner.rollout_model: exact`` solves)."""
    qps = build_exact(problem, schedules)
    solution = solve(qps)
    return (np.asarray(qps.cost(solution.x)), np.asarray(solution.status),
            median_time(solve, qps, repeats=repeats))


def _control_loop_inputs(setup: MPCSetup):
    problem, timers = walking_root(setup)
    return problem, rollout_schedules(jax.random.key(1), timers, 1, setup)[0]


@functools.cache
def _control_loop_programs(setup: MPCSetup):
    """(warm-started, cold) MPC solves of ``setup`` (build + solve, batch 1), jitted."""
    return (jax.jit(lambda p, s, w: solve_mpc(p, s, setup, w)),
            jax.jit(lambda p, s: solve_mpc(p, s, setup)))


def control_loop_latency(setup: MPCSetup, ticks: int = 60) -> dict:
    """Median latency of one warm-started MPC solve (build + solve, batch 1) at 250 Hz ticks."""
    problem, schedule = _control_loop_inputs(setup)
    step, cold = _control_loop_programs(setup)
    result = step(problem, schedule, cold(problem, schedule).solution)
    warm_times, cold_times, iterations = [], [], []
    for tick in range(ticks):
        # The next tick: the base has moved on by 4 ms and the measurement is a little noisy.
        state = problem.state.at[0].add(0.3 * 0.004).at[3].add(0.01 * np.sin(tick))
        problem = problem._replace(state=state)
        start = time.perf_counter()
        result = jax.block_until_ready(step(problem, schedule, result.solution))
        warm_times.append(time.perf_counter() - start)
        iterations.append(int(result.solution.iterations))
        start = time.perf_counter()
        jax.block_until_ready(cold(problem, schedule))
        cold_times.append(time.perf_counter() - start)
    return {"warm_median_ms": 1e3 * float(np.median(warm_times)),
            "warm_p95_ms": 1e3 * float(np.percentile(warm_times, 95)),
            "cold_median_ms": 1e3 * float(np.median(cold_times)),
            "warm_iterations_median": float(np.median(iterations))}


def breakdown(setup: MPCSetup, batch: int = 1920, repeats: int = 5, seed: int = 0,
              **solver) -> dict:
    """Where the time of one batch goes: setup (scaling + factorisation), per-iteration time,
    and the time lost to stragglers (the batch runs until its slowest problem stops):
    ``ms_if_all_stopped_at_median`` is the setup and the median's iterations of the whole
    batch; ``ms_at_mean_iterations`` the setup and the mean's, what the batch would take if
    every problem cost only its own iterations at the full batch's per-QP rate (the tails'
    levels at their best: their iterations in smaller batches at the same cost a problem).

    Timed with fixed iteration counts (tolerances that never trigger, ρ fixed): the setup is the
    intercept and the per-iteration time the slope of time against iterations (its share of
    the termination checks included). ``solver`` overrides solver settings (e.g.
    ``unroll=True``). ``iteration_bytes`` is what one iteration must at least move in float32
    (read x, q, v, l, u, write x, v: (3n + 4m)·4 bytes a QP), so ``bandwidth_gb_s`` is a lower
    bound of the memory traffic an iteration achieves, to compare with the device's."""
    qps = rollout_qps(setup, batch, seed)
    settings = dict(dataclasses.asdict(setup.solver), **solver)

    def fixed(iterations):
        fixed_settings = dict(settings, max_iter=iterations, eps_abs=1e-12, eps_rel=1e-12,
                              eps_prim_inf=1e-12, eps_dual_inf=1e-12, adaptive_rho=False,
                              tail_fraction=0.0, large_tail_fraction=0.0)
        return jax.jit(lambda qp: admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u, **fixed_settings).x)

    check = setup.solver.check_termination
    low, high = check, check * 11
    programs = (fixed(low), fixed(high), jit_solve(settings))
    compile_all([(fn, (qps,)) for fn in programs])
    t_low, t_high, total = (median_time(fn, qps, repeats=repeats) for fn in programs)
    per_iteration = max(t_high - t_low, 0.0) / (high - low)
    setup_time = max(t_low - low * per_iteration, 0.0)
    solve = programs[2]
    solution = solve(qps)
    iterations = np.asarray(solution.iterations)
    at_median = setup_time + float(np.median(iterations)) * per_iteration
    at_mean = setup_time + float(np.mean(iterations)) * per_iteration
    n, m = qps.q.shape[-1], qps.l.shape[-1]
    iteration_bytes = (3 * n + 4 * m) * 4 * batch
    return {"batch": batch, "solver": solver, "solve_ms": 1e3 * total, "setup_ms": 1e3 * setup_time,
            "per_iteration_us": 1e6 * per_iteration, "iteration_bytes": iteration_bytes,
            "bandwidth_gb_s": iteration_bytes / per_iteration / 1e9 if per_iteration else None,
            "iterations_median": float(np.median(iterations)),
            "iterations_p99": float(np.percentile(iterations, 99)),
            "iterations_max": int(iterations.max()),
            "iterations_mean": float(np.mean(iterations)),
            "ms_if_all_stopped_at_median": 1e3 * at_median,
            "ms_at_mean_iterations": 1e3 * at_mean,
            "straggler_share": max(total - at_median, 0.0) / total,
            "setup_share": setup_time / total}


def _float64_costs(qps, settings: dict) -> np.ndarray:
    """P̃ of a float64 solve of the same QPs on the default device (the reference)."""
    host = np.asarray
    with jax.enable_x64(True):
        qps64 = jax.tree.map(lambda a: jnp.asarray(host(a), jnp.float64)
                             if jnp.issubdtype(a.dtype, jnp.floating) else a, qps)
        solution = jit_solve(settings)(qps64)
        return host(qps64.cost(solution.x)), solution


def _accuracy_row(name: str, costs, iterations, status, reference) -> dict:
    costs, iterations, status = (np.asarray(a) for a in (costs, iterations, status))
    difference = np.abs(costs - reference) / np.abs(reference)
    return {"run": name, "iterations_median": float(np.median(iterations)),
            "iterations_max": int(iterations.max()),
            "solved_fraction": float(np.mean(status == admm.Status.SOLVED)),
            "cost_difference_to_float64_median": float(np.median(difference)),
            "cost_difference_to_float64_max": float(difference.max())}


def _print_accuracy(row: dict, label: str) -> None:
    print(f"  {label:<30} iterations median {row['iterations_median']:.0f} max "
          f"{row['iterations_max']:>5}, solved {100 * row['solved_fraction']:6.2f} %, P̃ vs "
          f"float64 median {100 * row['cost_difference_to_float64_median']:.3f} % max "
          f"{100 * row['cost_difference_to_float64_max']:.2f} %", flush=True)


def numerics(setup: MPCSetup, batch: int = 1920, seed: int = 0) -> list[dict]:
    """One batch solved in float32 on each platform at hand (the device, and the CPU) and in
    float64 on the device: iterations, solved fraction and the tracking cost's difference to
    float64's. Separates the device's arithmetic from the algorithm."""
    qps = rollout_qps(setup, batch, seed)
    settings = dataclasses.asdict(setup.solver)
    reference, solution64 = _float64_costs(qps, settings)
    rows = [_accuracy_row(f"{jax.devices()[0].platform} float64", reference,
                          solution64.iterations, solution64.status, reference)]
    devices = [jax.devices()[0]]
    try:
        if jax.devices()[0].platform != "cpu":
            devices.append(jax.devices("cpu")[0])
    except RuntimeError:
        pass
    solve = jit_solve(settings)
    for device in devices:
        on_device = jax.device_put(qps, device)
        solution = solve(on_device)
        rows.append(_accuracy_row(f"{device.platform} float32", on_device.cost(solution.x),
                                  solution.iterations, solution.status, reference))
    for row in rows:
        _print_accuracy(row, row["run"])
    return rows


# Products the sweep tries on a GPU: TF32 tensor cores, and the multi-pass tensor-core
# algorithms that recover (nearly) float32 accuracy from bfloat16 or TF32 passes.
GPU_PRECISIONS = ("highest", "default", "BF16_BF16_F32_X3", "BF16_BF16_F32_X6",
                  "TF32_TF32_F32_X3")


def precision_sweep(setup: MPCSetup, batches=(1920, 122880),
                    precisions=GPU_PRECISIONS, repeats: int = 5, seed: int = 0,
                    compared: int = 7680) -> list[dict]:
    """The solver with each matmul precision (``admm.Settings.matmul_precision``) on the same
    rollout QPs: QP/s, solve time, iterations, solved fraction and P̃'s difference to a float64
    solve (of the first ``compared`` QPs). A precision the device rejects gets a row with its
    error instead of figures."""
    settings = dataclasses.asdict(setup.solver)
    solves = {precision: jit_solve(dict(settings, matmul_precision=precision))
              for precision in precisions}
    qps_of = {batch: rollout_qps(setup, batch, seed) for batch in batches}
    pairs = [(batch, precision) for batch in qps_of for precision in precisions]
    programs = dict(zip(pairs, compile_in_parallel(
        [(solves[precision], (qps_of[batch],)) for batch, precision in pairs]), strict=True))
    rows = []
    for batch, qps in qps_of.items():
        count = min(batch, compared)
        reference = _float64_costs(_first(qps, count), settings)[0]
        for precision in precisions:
            program, _ = programs[batch, precision]
            try:
                if isinstance(program, Exception):
                    raise program
                seconds = median_time(solves[precision], qps, repeats=repeats)
            except Exception as err:      # noqa: BLE001 - an unsupported algorithm: say which
                rows.append({"batch": batch, "precision": precision, "error": str(err)[:300]})
                print(f"  batch {batch:>6} {precision:<18} not supported: {str(err)[:120]}",
                      flush=True)
                continue
            solution = solves[precision](qps)
            row = _accuracy_row(precision, np.asarray(qps.cost(solution.x))[:count],
                                np.asarray(solution.iterations),
                                np.asarray(solution.status), reference)
            row.update(batch=batch, precision=precision, solve_ms=1e3 * seconds,
                       qps_per_s=batch / seconds)
            rows.append(row)
            _print_accuracy(row, f"batch {batch:>6} {precision:<18} {batch / seconds:>10,.0f} "
                                 "QP/s")
    return rows


def _first(qps: condensed.QP, count: int) -> condensed.QP:
    """The first ``count`` QPs of a batch of shared-P QPs (P and A stay as they are)."""
    return qps._replace(q=qps.q[:count], l=qps.l[:count], u=qps.u[:count],
                        constant=qps.constant[:count], offset=qps.offset[:count])


def dense_constraints(setup: MPCSetup, batch: int = 1920, repeats: int = 5,
                      seed: int = 0) -> dict:
    """One batch of rollout QPs with A given three ways: dense under ``jit`` (its values
    unseen: dense products), dense as numpy (``admm.solve`` finds its diagonal blocks), and
    as ``admm.BlockDiagonal``; median solve times [ms] with the MPC's solver settings."""
    qps = rollout_qps(setup, batch, seed)
    P, q, l, u = (np.asarray(a) for a in (qps.P, qps.q, qps.l, qps.u))
    dense = np.asarray(qps.A.todense())
    settings = dataclasses.asdict(setup.solver)
    traced = jax.jit(lambda P, q, A, l, u: admm.solve(P, q, A, l, u, **settings).x)
    row = {"batch": batch, "blocks_found": admm.block_count(dense),
           "dense_jit_ms": 1e3 * median_time(traced, P, q, dense, l, u, repeats=repeats),
           "dense_numpy_ms": 1e3 * median_time(
               lambda: admm.solve(P, q, dense, l, u, **settings).x, repeats=repeats),
           "block_diagonal_ms": 1e3 * median_time(
               lambda: admm.solve(P, q, qps.A, l, u, **settings).x, repeats=repeats)}
    print(f"A of batch {batch} given dense under jit {row['dense_jit_ms']:.1f} ms, dense "
          f"numpy ({row['blocks_found']} blocks found) {row['dense_numpy_ms']:.1f} ms, as "
          f"BlockDiagonal {row['block_diagonal_ms']:.1f} ms", flush=True)
    return row


def warm_start(setup: MPCSetup, rollouts: int = 120, rollout_max_iter: int = 50,
               depths=(1, 2, 3, 4), repeats: int = 5, seed: int = 0) -> list[dict]:
    """Do an expansion's rollouts need fewer ADMM iterations when warm-started from the parent?

    From the walking root, for a parent node at each depth (a random feasible path): its M
    rollouts are solved, then the M rollouts of each of its children (the parent's path + the
    child's contact + random completions: they share the parent's prefix) cold, and warm-started
    from the parent's solutions (their mean x and y, or the cheapest rollout's). Reports the
    iterations to tolerance (median, p90, max: the batch waits for the max) and, with the
    rollouts' solver settings (``evaluators.rollout_solver``: the planner's iteration cap), the
    solved fraction, the tracking cost's error against the solve to tolerance
    and the batch's solve time."""
    from mcts_jax import search, simulate
    from mcts_jax.evaluators import node_state, rollout_solver

    config = search.PlannerConfig(rollouts=rollouts, rollout_max_iter=rollout_max_iter)
    problem, timers = walking_root(setup)
    horizon, rules, table = config.depth, config.timing, jnp.asarray(contact.CONTACTS)
    build = jax.jit(lambda s: condensed.build_shared_qps(
        problem, contact.to_schedule(table[s], config.tree_dt, setup.mpc.dt), setup.robot,
        setup.mpc))

    def solver(settings: admm.Settings):
        keywords = dataclasses.asdict(settings)
        return jax.jit(lambda qp, x0, y0: admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u, **keywords,
                                                     warm_start=(x0, y0)))

    # To tolerance with the MPC's settings; at the planner's cap with the rollouts' own.
    exact, capped = solver(setup.solver), solver(rollout_solver(config, setup))
    print("rollouts of one expansion, cold or warm-started from the parent's solutions:",
          flush=True)
    rows = []
    for depth in depths:
        key = jax.random.key(seed + depth)
        prefix = contact.contact_index(contact.random_completion(key, timers, depth,
                                                                 config.tree_dt, rules))
        path = jnp.full(horizon, -1, jnp.int32).at[:depth].set(prefix)
        parent = node_state(timers, path, config.tree_dt)
        complete = functools.partial(simulate.complete, rollouts=rollouts,
                                     tree_dt=config.tree_dt, rules=rules,
                                     max_swing_legs=config.rollout_max_swing_legs)
        batch = jax.tree.map(lambda a: a[None], parent)
        parent_sequences = complete(jax.random.fold_in(key, 1), path[None],
                                    jnp.array([depth - 1]), prefix[-1:], batch)[0]
        parent_qps = build(parent_sequences)
        zeros_x = jnp.zeros(parent_qps.q.shape)
        zeros_y = jnp.zeros(parent_qps.l.shape)
        solved = exact(parent_qps, zeros_x, zeros_y)
        cheapest = int(jnp.argmin(parent_qps.cost(solved.x)))
        children = jnp.flatnonzero(contact.feasible_contacts(parent, rules))
        states = jax.vmap(contact.advance, in_axes=(None, 0, None))(parent, table[children],
                                                                    config.tree_dt)
        sequences = complete(jax.random.fold_in(key, 2), jnp.tile(path, (len(children), 1)),
                             jnp.full(len(children), depth), children, states)
        qps = build(sequences.reshape(-1, horizon))
        cold = (jnp.zeros(qps.q.shape), jnp.zeros(qps.l.shape))
        reference_cost = np.asarray(qps.cost(exact(qps, *cold).x))
        starts = {"cold": cold,
                  "parent mean": (jnp.broadcast_to(jnp.mean(solved.x, 0), qps.q.shape),
                                  jnp.broadcast_to(jnp.mean(solved.y, 0), qps.l.shape)),
                  "parent cheapest": (jnp.broadcast_to(solved.x[cheapest], qps.q.shape),
                                      jnp.broadcast_to(solved.y[cheapest], qps.l.shape))}
        for name, (x0, y0) in starts.items():
            iterations = np.asarray(exact(qps, x0, y0).iterations)
            at_cap = capped(qps, x0, y0)
            error = (np.abs(np.asarray(qps.cost(at_cap.x)) - reference_cost)
                     / np.maximum(np.abs(reference_cost), 1e-9))
            row = {"depth": depth, "children": int(len(children)), "qps": int(qps.q.shape[0]),
                   "start": name, "iterations_median": float(np.median(iterations)),
                   "iterations_p90": float(np.percentile(iterations, 90)),
                   "iterations_max": int(iterations.max()),
                   "capped_solved_fraction": float(np.mean(np.asarray(at_cap.status)
                                                           == admm.Status.SOLVED)),
                   "capped_cost_error_median": float(np.median(error)),
                   "capped_cost_error_p99": float(np.percentile(error, 99)),
                   "capped_solve_ms": 1e3 * median_time(capped, qps, x0, y0, repeats=repeats)}
            rows.append(row)
            print(f"  depth {depth} ({row['children']:2d} children, {row['qps']:4d} QPs) "
                  f"{name:<16} iterations median {row['iterations_median']:4.0f} p90 "
                  f"{row['iterations_p90']:4.0f} max {row['iterations_max']:4d} | at "
                  f"{rollout_max_iter}: solved {100 * row['capped_solved_fraction']:5.1f} %, "
                  f"P̃ error median {100 * row['capped_cost_error_median']:.2f} % p99 "
                  f"{100 * row['capped_cost_error_p99']:.2f} %, "
                  f"{row['capped_solve_ms']:.2f} ms", flush=True)
    return rows


def iteration_kernels(setup: MPCSetup, batches=(1920, 122880), repeats: int = 5,
                      seed: int = 0) -> list[dict]:
    """The solver's iterations as XLA operations against ``admm.Settings.iteration_kernel``
    'pallas' (``admm_kernel.step`` after the KKT product, ``admm_kernel.norms`` in the checks)
    on the same rollout QPs, timed in turns: QP/s of each, the ratio, and the largest
    difference of the two solutions' P̃ (relative) and iterations. Batches the kernels cannot
    run get a row with the error."""
    settings = dataclasses.asdict(setup.solver)
    solves = {kernel: jit_solve(dict(settings, iteration_kernel=kernel))
              for kernel in ("xla", "pallas")}
    qps_of = {batch: rollout_qps(setup, batch, seed) for batch in batches}
    programs = compile_in_parallel([(solve, (qps,)) for qps in qps_of.values()
                                    for solve in solves.values()])

    def seconds_of(solve, qps):
        start = time.perf_counter()
        jax.block_until_ready(solve(qps))
        return time.perf_counter() - start

    rows = []
    for index, (batch, qps) in enumerate(qps_of.items()):
        try:
            for program, _ in programs[2 * index:2 * index + 2]:
                if isinstance(program, Exception):
                    raise program
            xla, kernel = (solve(qps) for solve in solves.values())      # warm
            times = {name: [] for name in solves}
            for _ in range(repeats):
                for name, solve in solves.items():
                    times[name].append(seconds_of(solve, qps))
        except Exception as err:      # noqa: BLE001 - e.g. no Triton on this device: say so
            rows.append({"batch": batch, "error": str(err)[:300]})
            print(f"  batch {batch:>6}: the kernel did not run: {str(err)[:120]}", flush=True)
            continue
        seconds = {name: float(np.median(t)) for name, t in times.items()}
        costs = [np.asarray(qps.cost(solution.x)) for solution in (xla, kernel)]
        row = {"batch": batch, "xla_qps_per_s": batch / seconds["xla"],
               "pallas_qps_per_s": batch / seconds["pallas"],
               "speedup": seconds["xla"] / seconds["pallas"],
               "cost_difference_max": float(np.max(np.abs(costs[1] - costs[0])
                                                   / np.maximum(np.abs(costs[0]), 1e-9))),
               "iterations_difference_max": int(np.max(np.abs(
                   np.asarray(kernel.iterations) - np.asarray(xla.iterations))))}
        rows.append(row)
        print(f"  batch {batch:>6}: XLA {row['xla_qps_per_s']:>10,.0f} QP/s, kernel "
              f"{row['pallas_qps_per_s']:>10,.0f} QP/s ({row['speedup']:.2f}x); P̃ differs by "
              f"{100 * row['cost_difference_max']:.3f} % at most, iterations by "
              f"{row['iterations_difference_max']}", flush=True)
    return rows


def kernel_profile(setup: MPCSetup, batch: int, calls: int = 2, seed: int = 0) -> dict:
    """The kernels of one solve of a batch of rollout QPs (:func:`run`'s program), traced
    (``bench_profile.trace_kernels``), with the solve's iterations: the loop runs until its
    slowest problem stops, so an iteration launches about ``kernels_per_call`` over the max."""
    qps = rollout_qps(setup, batch, seed)
    report, solution = bench_profile.trace_kernels(
        jit_solve(dataclasses.asdict(setup.solver)), qps, calls=calls)
    iterations = np.asarray(solution.iterations)
    return dict(report, batch=batch,
                iterations_median=float(np.median(iterations)),
                iterations_max=int(iterations.max()))


def print_breakdown(row: dict) -> None:
    extra = "".join(f", {k}={v}" for k, v in row["solver"].items())
    print(f"one batch of {row['batch']}{extra}: {row['solve_ms']:.2f} ms = setup (scaling + "
          f"factorisation) {row['setup_ms']:.2f} ms ({100 * row['setup_share']:.0f} %) + "
          f"iterations at {row['per_iteration_us']:.1f} µs each (median "
          f"{row['iterations_median']:.0f}, p99 {row['iterations_p99']:.0f}, max "
          f"{row['iterations_max']}); stopped at the median it would take "
          f"{row['ms_if_all_stopped_at_median']:.2f} ms (stragglers "
          f"{100 * row['straggler_share']:.0f} %), with every problem's own iterations "
          f"(mean {row['iterations_mean']:.1f}) {row['ms_at_mean_iterations']:.2f} ms; an "
          f"iteration moves at least "
          f"{row['iteration_bytes'] / 1e6:.1f} MB"
          + (f" ({row['bandwidth_gb_s']:.0f} GB/s)" if row["bandwidth_gb_s"] else ""), flush=True)


def run_inputs(setup: MPCSetup, batch_sizes, seed: int = 0):
    """(the walking root's problem, {batch size: rollout schedules}) that :func:`run` times."""
    problem, timers = walking_root(setup)
    return problem, {batch: rollout_schedules(jax.random.key(seed + batch), timers, batch, setup)
                     for batch in batch_sizes}


def run_jobs(setup: MPCSetup, problem, schedules_of: dict, exact_count: int) -> list:
    """:func:`run`'s programs for its :func:`run_inputs`, as jobs of
    :func:`compile_in_parallel`: each batch size's build and solve, those of its first
    ``exact_count`` rollouts' own QPs, and the control loop's two MPC solves."""
    build, build_exact = jit_build(setup), jit_build_exact(setup)
    solve = jit_solve(dataclasses.asdict(setup.solver))
    step, cold = _control_loop_programs(setup)
    loop_problem, schedule = _control_loop_inputs(setup)
    jobs = [(cold, (loop_problem, schedule)),
            (step, (loop_problem, schedule,
                    jax.eval_shape(cold, loop_problem, schedule).solution))]
    for batch, schedules in schedules_of.items():
        exact = schedules[:min(batch, exact_count)]
        jobs += [(build, (problem, schedules)),
                 (solve, (jax.eval_shape(build, problem, schedules),)),
                 (build_exact, (problem, exact)),
                 (solve, (jax.eval_shape(build_exact, problem, exact),))]
    return jobs


def run(batch_sizes=(1, 120, 1920, 7680), repeats: int = 5, osqp_count: int = 480,
        exact_count: int = 480, setup: MPCSetup | None = None, seed: int = 0) -> dict:
    """Runs the benchmark; returns the figures (also printed). Each batch's solve and OSQP on
    its first ``osqp_count`` QPs are timed in ``repeats`` alternating rounds
    (:func:`side_by_side`): ``ratio`` is the rounds' median, ``ratio_range`` their range."""
    setup = MPCSetup() if setup is None else setup
    problem, schedules_of = run_inputs(setup, batch_sizes, seed)
    build, build_exact = jit_build(setup), jit_build_exact(setup)
    solve = jit_solve(dataclasses.asdict(setup.solver))
    print(f"compiling the builds and solves of {len(batch_sizes)} batch sizes …", flush=True)
    compile_s = compile_all(run_jobs(setup, problem, schedules_of, exact_count))
    print(f"compiled in {compile_s:.1f} s", flush=True)
    device = jax.devices()[0]
    report = {"device": f"{device.platform}:{device.device_kind}", "host": platform.node(),
              "jax": jax.__version__, "horizon": setup.mpc.horizon,
              "variables": setup.mpc.horizon * 12, "rows": setup.mpc.horizon * 20,
              "solver": dataclasses.asdict(setup.solver), "compile_s": compile_s,
              "batches": []}
    print(f"device {report['device']}, {report['variables']} variables, {report['rows']} rows, "
          f"eps {setup.solver.eps_abs:g}/{setup.solver.eps_rel:g}, rho {setup.solver.rho:g}; "
          "OSQP restarted from that rho at every QP (ratio), and carrying rho over from QP to "
          "QP (carried)")
    header = (f"{'batch':>6} {'ours QP/s':>11} {'OSQP QP/s':>10} {'ratio':>7} {'carried':>8} "
              f"{'ratio':>7} {'build ms':>9} {'solve ms':>9} {'iters med/max':>13} "
              f"{'OSQP iters':>10} {'dP~ OSQP med/max':>17} {'carried':>15} "
              f"{'shared err mean/max':>20} {'exact QP/s':>10}")
    print(header)
    for batch, schedules in schedules_of.items():
        qps = build(problem, schedules)
        build_time = median_time(build, problem, schedules, repeats=repeats)
        count = min(batch, osqp_count)
        timed = side_by_side(solve, qps, count, setup.solver, repeats)
        solve_time = timed["solve_s"]
        solution = solve(qps)
        costs = np.asarray(qps.cost(solution.x))
        exact = min(batch, exact_count)
        exact_costs, exact_status, exact_time = _exact_costs(build_exact, solve, problem,
                                                             schedules[:exact], repeats)
        shared_error = np.abs(costs[:exact] - exact_costs) / np.abs(exact_costs)
        row = {
            "batch": batch, "qps_per_s": batch / solve_time, **_osqp_figures(timed, costs[:count]),
            "build_ms": 1e3 * build_time,
            "solve_ms": 1e3 * solve_time,
            "iterations_median": float(np.median(solution.iterations)),
            "iterations_max": int(np.max(solution.iterations)),
            "solved_fraction": float(np.mean(np.asarray(solution.status) == admm.Status.SOLVED)),
            "osqp_compared": count,
            "carried": _osqp_figures(timed["carried"], costs[:count]),
            "shared_error_mean": float(np.mean(shared_error)),
            "shared_error_max": float(np.max(shared_error)),
            "exact_compared": exact,
            "exact_solved_fraction": float(np.mean(exact_status == admm.Status.SOLVED)),
            "exact_qps_per_s": exact / exact_time,
        }
        report["batches"].append(row)
        carried = row["carried"]
        print(f"{batch:>6} {row['qps_per_s']:>11.0f} {row['osqp_qps_per_s']:>10.0f} "
              f"{row['ratio']:>6.1f}x "
              f"{carried['osqp_qps_per_s']:>8.0f} {carried['ratio']:>6.1f}x "
              f"{row['build_ms']:>9.2f} {row['solve_ms']:>9.2f} "
              f"{row['iterations_median']:>6.0f}/{row['iterations_max']:<6d} "
              f"{row['osqp_iterations_median']:>10.0f} "
              f"{100 * row['cost_difference_to_osqp_median']:>7.2f}%/"
              f"{100 * row['cost_difference_to_osqp_max']:<7.2f}% "
              f"{100 * carried['cost_difference_to_osqp_median']:>6.2f}%/"
              f"{100 * carried['cost_difference_to_osqp_max']:<6.2f}% "
              f"{100 * row['shared_error_mean']:>9.2f}%/{100 * row['shared_error_max']:<6.2f}% "
              f"{row['exact_qps_per_s']:>10.0f}", flush=True)
    latency = control_loop_latency(setup)
    report["control_loop"] = latency
    print(f"control loop (batch 1, warm-started, build + solve): median "
          f"{latency['warm_median_ms']:.2f} ms, p95 {latency['warm_p95_ms']:.2f} ms, "
          f"{latency['warm_iterations_median']:.0f} iterations; cold "
          f"{latency['cold_median_ms']:.2f} ms")
    return report


def main(args) -> None:
    setup = MPCSetup() if args.setup is None else args.setup
    report = run(batch_sizes=tuple(args.batch), repeats=args.repeats, setup=setup,
                 osqp_count=args.osqp_count, exact_count=args.exact_count)
    if args.breakdown:
        report["breakdowns"] = [breakdown(setup, batch, repeats=args.repeats)
                                for batch in args.batch]
        for row in report["breakdowns"]:
            print_breakdown(row)
    if args.profile:
        report["kernel_profiles"] = [kernel_profile(setup, batch) for batch in args.batch]
        for row in report["kernel_profiles"]:
            bench_profile.print_profile(row)
    if args.dense_a:
        report["dense_constraints"] = dense_constraints(setup, repeats=args.repeats)
    if args.warm_start:
        report["warm_start"] = warm_start(setup, repeats=args.repeats)
    if args.precisions:
        report["precision_sweep"] = precision_sweep(setup, tuple(args.batch),
                                                    tuple(args.precisions), args.repeats)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.json}")
