"""``mcts-gait bench generate``: dataset-generation speed on MJX, for several robot counts.

Per robot count B (robots sharded over all devices): compile seconds (the round and the three
parts below, compiled together in parallel threads), then the median of
``--rounds`` planning rounds once every robot walks, as trees per minute and robot-steps per
second, split into the planner (``vmap`` of the search), the controller + MPC and the physics
(80 MJX steps with the controller, minus the same steps without it), each timed alone on the same
state; and memory per robot (GPU: peak device memory; CPU: resident-memory growth). Robots settle
for one round only here (the dataset's 0.5 s of standing plans nothing), so the timed rounds are
walking rounds. Writes JSON with ``--json``.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import statistics
import time

import jax
import jax.numpy as jnp

from mcts_gait.bench_qp import compile_all
from sim import mjx_loop
from train.generate import GenerateConfig, robot_sharding, sharded_round

PAPER_TREES = 26_563


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _peak_device_mb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def _timed(function, state, repeats):
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(function(state))
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds)


def measure(config: GenerateConfig, robots: int, rounds: int) -> dict:
    """The figures of one robot count (see the module doc)."""
    round_time = config.episode.plan_every * config.episode.timestep
    config = dataclasses.replace(config, episode=dataclasses.replace(
        config.episode, settle_time=round_time))
    rss_before = _rss_mb()
    simulation = mjx_loop.BatchSimulation(robots, config.batch())
    sharding = robot_sharding(robots)
    state = jax.device_put(simulation.init(jax.random.key(0)), sharding)
    round_function = sharded_round(simulation, sharding)
    plan = jax.jit(jax.vmap(simulation._plan))
    physics = jax.jit(jax.vmap(simulation._physics))

    def bare_physics(state):
        def one(robot):
            model = simulation._robot_model(robot)

            def step(data, _):
                return mjx_loop.physics_advance(model, mjx_loop.physics_forward(model, data)), None
            return jax.lax.scan(step, robot.data, None, length=config.episode.plan_every)[0]
        return jax.vmap(one)(state)

    bare = jax.jit(bare_physics)
    # The round and the three parts timed alone compile together, in parallel threads (the
    # planner alone takes minutes); compile_s is that pass.
    start = time.perf_counter()
    compile_all([(function, (state,)) for function in (round_function, plan, physics, bare)])
    compile_seconds = time.perf_counter() - start
    state, record = round_function(state)                    # robots settle
    jax.block_until_ready(record)
    seconds, trees = [], []
    for _ in range(rounds):
        start = time.perf_counter()
        state, record = round_function(state)
        planned = int(jnp.sum(jax.block_until_ready(record.planned)))
        seconds.append(time.perf_counter() - start)
        trees.append(planned)
    repeats = max(1, min(rounds, 3))
    planner_s = _timed(plan, state, repeats)
    loop_s = _timed(physics, state, repeats)
    physics_s = _timed(bare, state, repeats)
    median = statistics.median(seconds)
    trees_per_round = statistics.median(trees)
    peak = _peak_device_mb()
    memory = (peak if peak is not None else _rss_mb() - rss_before) / robots
    result = {
        "robots": robots, "compile_s": round(compile_seconds, 1), "round_s": median,
        "trees_per_round": trees_per_round,
        "trees_per_minute": trees_per_round / median * 60.0,
        "robot_steps_per_s": robots * config.episode.plan_every / median,
        "planner_s": planner_s, "controller_mpc_s": max(loop_s - physics_s, 0.0),
        "physics_s": physics_s, "memory_mb_per_robot": memory,
        "memory_kind": "peak device memory" if peak is not None else "host RSS growth",
        "minutes_for_paper_dataset": PAPER_TREES / max(trees_per_round / median * 60.0, 1e-9),
    }
    return result


def print_header() -> None:
    """The column names of :func:`print_row`."""
    print(f"{'robots':>7} {'compile s':>9} {'round s':>8} {'trees/min':>10} {'steps/s':>9} "
          f"{'planner s':>9} {'ctrl+MPC s':>10} {'physics s':>9} {'MB/robot':>8} "
          f"{'26,563 trees [min]':>18}", flush=True)


def print_row(r: dict) -> None:
    """One robot count's figures (of :func:`measure`) as a table row."""
    print(f"{r['robots']:>7} {r['compile_s']:>9.1f} {r['round_s']:>8.2f} "
          f"{r['trees_per_minute']:>10.1f} {r['robot_steps_per_s']:>9.0f} "
          f"{r['planner_s']:>9.2f} {r['controller_mpc_s']:>10.2f} {r['physics_s']:>9.2f} "
          f"{r['memory_mb_per_robot']:>8.1f} {r['minutes_for_paper_dataset']:>18.1f}",
          flush=True)


def main(args, config: GenerateConfig) -> int:
    devices = jax.devices()
    header = (f"bench generate: {len(devices)} {devices[0].platform} device(s) "
              f"({devices[0].device_kind}), M = {config.planner.rollouts}, "
              f"dt = {config.planner.tree_dt} s, horizon {config.planner.horizon} s")
    print(header, flush=True)
    print_header()
    results = []
    for robots in args.batch:
        if robots % len(devices):
            print(f"{robots:>7} skipped: not a multiple of {len(devices)} devices", flush=True)
            continue
        r = measure(config, robots, args.rounds)
        results.append(r)
        print_row(r)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"header": header, "devices": len(devices),
                           "platform": devices[0].platform, "results": results}, f, indent=1)
    return 0
