"""Dataset generation: vanilla MCTS trees from many randomised robots in MJX (``mcts-gait
generate``).

``generate`` runs planning rounds of a ``sim.mjx_loop.BatchSimulation`` with the robot axis
split over all devices of a ``jax.sharding.Mesh`` (``shard_map``: each device runs its own
robots, no collective couples them), gathers each round's trees to the host and writes them
every ``dataset.rounds_per_shard`` rounds as one shard (``train.dataset``), with the generator's
state, so that the same command continues a run that was killed. The same seed gives the same
dataset. On a CPU the one XLA device spreads the work over the cores with its own threads
(splitting the CPU into several XLA devices, ``--xla_force_host_platform_device_count``, makes
XLA:CPU 0.10 hang in the planner's program, so the command does not offer it).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mcts_gait import config_path
from sim import mjx_loop, randomize
from sim.config import load_config
from train.dataset import DatasetWriter, episode_id


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Attributes:
      rounds_per_shard: planning rounds written together as one shard (and one resume point).
    """

    rounds_per_shard: int = 8

    def __post_init__(self):
        if self.rounds_per_shard < 1:
            raise ValueError("dataset.rounds_per_shard must be at least 1")


@dataclasses.dataclass(frozen=True)
class GenerateConfig(mjx_loop.BatchConfig):
    """``mcts-gait generate``'s config: the MJX loop's sections and ``dataset``."""

    dataset: DatasetConfig = DatasetConfig()

    def __post_init__(self):
        super().__post_init__()
        if self.episode.gait != "mcts":
            raise ValueError("a tree dataset needs episode.gait: mcts")

    def batch(self) -> mjx_loop.BatchConfig:
        """The MJX loop's part of the config."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(mjx_loop.BatchConfig)}
        return mjx_loop.BatchConfig(**fields)


def load_generate_config(path: str | os.PathLike | None = None,
                         overrides: Sequence[str] = ()) -> GenerateConfig:
    """Reads a generate config (default: the shipped ``generate.yaml``) with overrides (a
    relative ``model`` as in ``sim.config.load_config``)."""
    return load_config(config_path(path if path is not None else "generate"), GenerateConfig,
                       overrides)


def robot_sharding(robots: int, devices: Sequence[jax.Device] | None = None) -> NamedSharding:
    """The robot axis split over ``devices`` (default: all); raises ValueError unless the robot
    count is a multiple of the device count."""
    devices = list(jax.devices() if devices is None else devices)
    if robots % len(devices):
        raise ValueError(f"{robots} robots do not split over {len(devices)} devices: use a "
                         f"multiple of {len(devices)}")
    return NamedSharding(Mesh(np.array(devices), ("robots",)), PartitionSpec("robots"))


def sharded_round(simulation: mjx_loop.BatchSimulation, sharding: NamedSharding):
    """The planning round with each device running its own robots (``shard_map``): no
    collective couples the devices, so the searches' loops stop per device."""
    spec = sharding.spec
    return jax.jit(jax.shard_map(simulation._round, mesh=sharding.mesh, in_specs=spec,
                                 out_specs=spec, check_vma=False))


def host_trees(record: mjx_loop.RoundRecord, round_index: int,
               first_robot: int = 0) -> dict[str, np.ndarray]:
    """The planned trees of one round as the dataset's tree and node arrays (numpy); robot
    ids count from ``first_robot`` (a process's offset)."""
    r = jax.device_get(record)
    local = np.flatnonzero(r.planned)
    robots = local + first_robot
    valid = r.node_valid[local]                                     # [T, C]
    counts = valid.sum(axis=1)
    tree_of, node_of = np.nonzero(valid)
    chosen = local[tree_of]
    return {
        "root_features": r.root_features[local].astype(np.float32),
        "plan": r.plan[local].astype(np.int8), "status": r.status[local].astype(np.int8),
        "expansions": r.expansions[local].astype(np.int32),
        "robot": robots.astype(np.int32), "episode": episode_id(robots, r.episode[local]),
        "time": r.time[local].astype(np.float32), "params": r.params[local].astype(np.float32),
        "node_offset": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "sequence": r.sequence[chosen, node_of].astype(np.int8),
        "target": r.target[chosen, node_of].astype(np.float32),
        "visits": r.visits[chosen, node_of].astype(np.int32),
        "depth": r.depth[chosen, node_of].astype(np.int8),
        "round": np.full(len(robots), round_index, np.int32),
    }


def merge_trees(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenates rounds' tree arrays into one shard (node offsets renumbered)."""
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "node_offset"}
    offsets, start = [np.zeros(1, np.int64)], 0
    for p in parts:
        offsets.append(p["node_offset"][1:] + start)
        start += int(p["node_offset"][-1])
    merged["node_offset"] = np.concatenate(offsets)
    merged.pop("round")
    return merged


def save_state(state: mjx_loop.RobotState) -> dict[str, np.ndarray]:
    """The generator's state as numpy arrays (PRNG keys as their raw data)."""
    leaves = jax.tree.leaves(state)
    out = {}
    for i, leaf in enumerate(leaves):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out[f"leaf{i:04d}"] = np.asarray(jax.device_get(leaf))
    return out


def load_state(path: str, template: mjx_loop.RobotState) -> mjx_loop.RobotState:
    """A state saved by :func:`save_state`, in the structure of ``template``."""
    leaves, treedef = jax.tree.flatten(template)
    with np.load(path) as saved:
        if len(saved.files) != len(leaves):
            raise ValueError(f"{path} does not hold a generator state of this config")
        restored = []
        for i, leaf in enumerate(leaves):
            value = saved[f"leaf{i:04d}"]
            if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
                value = jax.random.wrap_key_data(value)
            elif value.shape != leaf.shape:
                raise ValueError(f"{path} does not hold a generator state of this config")
            restored.append(value)
    return jax.tree.unflatten(treedef, restored)


def generate(config: GenerateConfig, *, robots: int, trees: int, out: str, seed: int = 0,
             devices: Sequence[jax.Device] | None = None,
             on_round: Callable[[int, float], None] | None = None,
             stop_after_shards: int | None = None) -> dict:
    """Generates (or continues) the dataset in ``out`` until it holds at least ``trees`` trees
    (the last shard completes its rounds). ``on_round(trees_this_round, seconds)`` is called
    after every round (the progress bar); ``stop_after_shards`` stops early (for tests).

    Under ``jax.distributed`` every process runs this with the same arguments: each its own
    ``robots`` robots on its local devices (robot ids from process · robots, PRNG key
    ``fold_in(key(seed), process)`` for processes > 0), its own shards and state, into the one
    folder and manifest; all stop once the dataset as a whole holds ``trees``.

    Returns a summary: trees, nodes, shards, rounds, seconds and whether it resumed."""
    if trees < 1:
        raise ValueError(f"trees must be at least 1, got {trees}")
    process, processes = jax.process_index(), jax.process_count()
    simulation = mjx_loop.BatchSimulation(robots, config.batch())
    writer = DatasetWriter(out, config=config, seed=seed, robots=robots,
                           depth_limit=config.planner.depth,
                           parameter_names=randomize.PARAMETER_NAMES,
                           process=process, processes=processes)
    sharding = robot_sharding(robots, jax.local_devices() if devices is None else devices)
    key = jax.random.key(seed)
    state = simulation.init(key if process == 0 else jax.random.fold_in(key, process))
    resumed = writer.resume_state is not None
    if resumed:
        state = load_state(writer.resume_state, state)
    state = jax.device_put(state, sharding)
    round_function = sharded_round(simulation, sharding)
    start, shards = time.perf_counter(), 0
    while writer.trees < trees and (stop_after_shards is None or shards < stop_after_shards):
        parts = []
        for _ in range(config.dataset.rounds_per_shard):
            began = time.perf_counter()
            state, record = round_function(state)
            parts.append(host_trees(record, writer.rounds + len(parts), process * robots))
            if on_round is not None:
                on_round(len(parts[-1]["robot"]), time.perf_counter() - began)
        writer.write_shard(merge_trees(parts), len(parts), save_state(state))
        shards += 1
    return {"trees": writer.trees, "nodes": writer.manifest["nodes"],
            "shards": len(writer.manifest["shards"]), "rounds": writer.rounds,
            "seconds": time.perf_counter() - start, "resumed": resumed,
            "out": os.path.abspath(out)}
