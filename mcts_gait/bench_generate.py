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
from collections.abc import Callable
from typing import Any, NamedTuple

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


class Programs(NamedTuple):
    """One robot count's batch simulation, its first state and the programs :func:`measure`
    times: the sharded planning round, and the planner, the controller + physics loop and
    the bare physics of a round, each alone."""
    config: GenerateConfig
    robots: int
    rss_before_mb: float      # the host's resident memory before the simulation was made
    state: Any
    round_function: Callable
    plan: Callable
    physics: Callable
    bare: Callable

    def jobs(self) -> list:
        """The four programs as jobs of ``bench_qp.compile_in_parallel``."""
        return [(function, (self.state,))
                for function in (self.round_function, self.plan, self.physics, self.bare)]


def programs(config: GenerateConfig, robots: int) -> Programs:
    """The simulation of ``robots`` robots of ``config`` (settling for one round only) and
    the programs of :func:`measure`, not yet compiled."""
    rss_before = _rss_mb()
    round_time = config.episode.plan_every * config.episode.timestep
    config = dataclasses.replace(config, episode=dataclasses.replace(
        config.episode, settle_time=round_time))
    simulation = mjx_loop.BatchSimulation(robots, config.batch())
    sharding = robot_sharding(robots)
    state = jax.device_put(simulation.init(jax.random.key(0)), sharding)

    def bare_physics(state):
        def one(robot):
            model = simulation._robot_model(robot)

            def step(data, _):
                return mjx_loop.physics_advance(model, mjx_loop.physics_forward(model, data)), None
            return jax.lax.scan(step, robot.data, None, length=config.episode.plan_every)[0]
        return jax.vmap(one)(state)

    return Programs(config, robots, rss_before, state, sharded_round(simulation, sharding),
                    jax.jit(jax.vmap(simulation._plan)), jax.jit(jax.vmap(simulation._physics)),
                    jax.jit(bare_physics))


def measure(prepared: Programs, rounds: int) -> dict:
    """The figures of one robot count (see the module doc), from its :func:`programs` (which
    may have been compiled before)."""
    # The round and the three parts timed alone compile together, in parallel threads (the
    # planner alone takes minutes); compile_s is that pass.
    start = time.perf_counter()
    compile_all(prepared.jobs())
    compile_seconds = time.perf_counter() - start
    state, record = prepared.round_function(prepared.state)     # robots settle
    jax.block_until_ready(record)
    seconds, trees = [], []
    for _ in range(rounds):
        start = time.perf_counter()
        state, record = prepared.round_function(state)
        planned = int(jnp.sum(jax.block_until_ready(record.planned)))
        seconds.append(time.perf_counter() - start)
        trees.append(planned)
    plan, physics, bare = prepared.plan, prepared.physics, prepared.bare
    config, robots = prepared.config, prepared.robots
    repeats = max(1, min(rounds, 3))
    planner_s = _timed(plan, state, repeats)
    loop_s = _timed(physics, state, repeats)
    physics_s = _timed(bare, state, repeats)
    median = statistics.median(seconds)
    trees_per_round = statistics.median(trees)
    peak = _peak_device_mb()
    memory = (peak if peak is not None else _rss_mb() - prepared.rss_before_mb) / robots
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
        r = measure(programs(config, robots), args.rounds)
        results.append(r)
        print_row(r)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"header": header, "devices": len(devices),
                           "platform": devices[0].platform, "results": results}, f, indent=1)
    return 0
