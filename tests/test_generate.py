"""The MJX loop and dataset generation: agreement with C MuJoCo, randomisation ranges,
determinism, resume after kill -9, damaged shards, the reader (tiny: 2 robots, M = 2)."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim import loop, mjx_loop, randomize
from sim.config import load_run_config
from train import dataset
from train.generate import generate, load_generate_config

TINY = ["planner.rollouts=2", "planner.max_expansions=4", "planner.capacity=65",
        "episode.settle_time=0.08", "episode.duration=0.24", "dataset.rounds_per_shard=2"]
TREES = 8          # 2 robots × 2 rounds per shard: 2 shards


def _command(out):
    return [sys.executable, "-m", "mcts_gait.cli", "generate", "--robots", "2", "--trees",
            str(TREES), "--out", str(out), "--no-progress",
            *[a for item in TINY for a in ("--set", item)]]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "reference"
    config = load_generate_config(None, TINY)
    result = generate(config, robots=2, trees=TREES, out=str(out), seed=0)
    return out, result


def test_mjx_and_c_mujoco_give_the_same_trot(tmp_path):
    """1.04 s (0.5 s standing, then a 1.4 Hz trot at 0.3 m/s) with the same controller: the base
    positions at every plan instant agree within 1 mm (measured: 0.11 mm after 1.6 s)."""
    run = load_run_config("demo", ["sim.gait=trot", "sim.duration=1.04", "sim.push.force=0"])
    values = dict(forward=0.3, lateral=0.0, yaw_rate=0.0, step_height=0.07, payload=0.0,
                  swing_kp=900.0, swing_kd=30.0, height_offset=0.0, push_force=0.0,
                  push_duration=0.1, push_interval=3.0, push_swing_phase=0.0)
    fixed = randomize.RandomizeConfig(**{k: (v, v) for k, v in values.items()})
    episode = mjx_loop.EpisodeConfig(duration=5.0, gait="trot",
                                     trot_frequency=run.sim.trot_frequency,
                                     trot_duty=run.sim.trot_duty)
    batch = mjx_loop.BatchSimulation(1, mjx_loop.BatchConfig(
        mpc=run.mpc, solver=run.solver, planner=run.planner, episode=episode, randomize=fixed))
    state = batch.init(jax.random.key(0))
    mjx_positions = []
    for _ in range(13):
        state, _ = batch.round(state)
        mjx_positions.append(np.asarray(state.data.qpos[0, :3]))
    c_positions = []

    def on_step(simulation):
        if round(simulation.data.time / 0.001) % 80 == 0:
            c_positions.append(simulation.data.qpos[:3].copy())

    loop.Simulation(run).run(str(tmp_path / "c-loop"), on_step=on_step)
    mjx_positions, c_positions = np.array(mjx_positions), np.array(c_positions)[:13]
    assert c_positions[-1, 0] > 0.08                   # it walked forward
    np.testing.assert_allclose(mjx_positions, c_positions, atol=1e-3)


def test_randomised_parameters_stay_inside_their_ranges():
    config = randomize.RandomizeConfig()
    params = jax.vmap(lambda k: randomize.sample(k, config))(
        jax.random.split(jax.random.key(3), 2000))
    for field in dataclasses.fields(config):
        low, high = getattr(config, field.name)
        values = np.asarray(getattr(params, field.name))
        assert values.min() >= low and values.max() <= high, field.name
        assert values.max() - values.min() > 0.9 * (high - low), field.name   # spread out
    direction = np.asarray(params.push_direction)
    assert direction.min() >= 0 and direction.max() < 2 * np.pi
    with pytest.raises(ValueError, match="randomize.payload"):
        randomize.RandomizeConfig(payload=(2.0, 1.0))


def test_the_payload_enters_the_model_and_the_mpc():
    robot = randomize.RobotParameters(*[np.float32(0.0)] * 13)._replace(payload=np.float32(3.0))
    from mpc_jax.robot import RobotParams
    nominal = RobotParams()
    body = randomize.rigid_body(robot, nominal)
    np.testing.assert_allclose(float(body.mass), nominal.mass + 3.0, rtol=1e-6)
    mass, inertia = randomize.body_fields(robot, jnp.array([0.0, 9.0, 1.0]),
                                          jnp.ones((3, 3)), base=1)
    np.testing.assert_allclose(np.asarray(mass), [0.0, 12.0, 1.0])
    np.testing.assert_allclose(np.asarray(inertia)[1], [12 / 9] * 3, rtol=1e-6)


def test_a_generated_dataset_reads_back(tiny_dataset):
    out, result = tiny_dataset
    assert result["trees"] >= TREES and result["shards"] >= 2        # the first round settles
    summary = dataset.summary(str(out))
    assert summary["trees"] == result["trees"] and summary["damaged"] == []
    assert summary["robots_with_trees"] == 2 and summary["schema"] == dataset.SCHEMA_VERSION
    assert summary["episodes"] >= 4                  # 0.24 s episodes: robots were reset
    times = np.concatenate([a["time"] for a in dataset.TreeDataset(str(out)).shards()])
    assert times.max() < 0.24 and times.min() >= 0.08   # planned while walking, per episode
    data = dataset.TreeDataset(str(out))
    assert data.feature_size == 30 + 4 * 8
    for arrays in data.shards():
        counts = np.diff(arrays["node_offset"])
        assert (counts > 0).all()                        # every tree has scored nodes
        assert np.isfinite(arrays["target"]).all() and (arrays["visits"] >= 1).all()
        assert ((arrays["depth"] >= 1) & (arrays["depth"] <= 8)).all()
        # A node's sequence is set exactly up to its depth.
        set_entries = (arrays["sequence"] >= 0).sum(axis=1)
        np.testing.assert_array_equal(set_entries, arrays["depth"])
        assert ((arrays["plan"] >= 0) & (arrays["plan"] < 16)).all()


def test_the_reader_batches_filters_and_splits_by_episode(tiny_dataset):
    out, _ = tiny_dataset
    data = dataset.TreeDataset(str(out))
    everything = dataset.NodeFilter(split="all")
    total = sum(len(a["target"]) for a in data.node_arrays(everything))
    assert total == data.nodes
    batches = list(data.batches(16, everything, shuffle=True, seed=1))
    assert all(b["features"].shape == (16, data.feature_size) for b in batches)
    assert sum(b["weight"].sum() for b in batches) == total
    deep = dataset.NodeFilter(split="all", min_depth=2, min_visits=2)
    for arrays in data.node_arrays(deep):
        assert (arrays["depth"] >= 2).all() and (arrays["visits"] >= 2).all()
    half = dict(validation_fraction=0.5)
    train = np.concatenate([a["episode"] for a in data.node_arrays(
        dataset.NodeFilter(split="train", **half))])
    val = np.concatenate([a["episode"] for a in data.node_arrays(
        dataset.NodeFilter(split="val", **half))])
    assert len(train) + len(val) == total
    assert not set(train.tolist()) & set(val.tolist())


def test_a_damaged_shard_is_named(tiny_dataset, tmp_path):
    out, _ = tiny_dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shard = copy / dataset.read_manifest(str(copy))["shards"][1]["file"]
    shard.write_bytes(shard.read_bytes()[:1000])                      # truncated
    summary = dataset.summary(str(copy))
    assert [d["file"] for d in summary["damaged"]] == [shard.name]
    with pytest.raises(dataset.DatasetError, match=f"shard .*{shard.name} is damaged"):
        list(dataset.TreeDataset(str(copy)).shards())
    with pytest.raises(dataset.DatasetError, match="no manifest.json"):
        dataset.read_manifest(str(tmp_path))


def test_another_config_cannot_continue_a_dataset(tiny_dataset):
    out, _ = tiny_dataset
    other = load_generate_config(None, TINY + ["planner.rollouts=3"])
    with pytest.raises(dataset.DatasetError, match="config_hash"):
        generate(other, robots=2, trees=TREES, out=str(out), seed=0)


def test_kill_9_then_the_same_command_gives_the_same_dataset(tiny_dataset, tmp_path):
    """A subprocess is killed (SIGKILL) once its first shard is committed; the same command
    then finishes: the dataset equals the uninterrupted in-process one, array for array."""
    reference, _ = tiny_dataset
    out = tmp_path / "killed"
    env = dict(os.environ)          # the suite's XLA flags and compilation cache (conftest)
    process = subprocess.Popen(_command(out), env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and process.poll() is None:
        if manifest.exists() and json.loads(manifest.read_text())["shards"]:
            break
        time.sleep(0.05)
    assert process.poll() is None, process.stderr.read().decode()[-2000:]
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert len(dataset.read_manifest(str(out))["shards"]) == 1
    finished = subprocess.run(_command(out), env=env, capture_output=True, text=True,
                              timeout=600)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert "continuing" in finished.stdout
    ours, theirs = dataset.read_manifest(str(out)), dataset.read_manifest(str(reference))
    assert ours["trees"] == theirs["trees"] and len(ours["shards"]) == len(theirs["shards"])
    for a, b in zip(dataset.TreeDataset(str(out)).shards(),
                    dataset.TreeDataset(str(reference)).shards(), strict=True):
        for name in dataset.TREE_ARRAYS + dataset.NODE_ARRAYS:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_two_processes_write_one_dataset(tiny_dataset, tmp_path):
    """``generate --processes 2`` started twice (jax.distributed on CPU, one device each): one
    manifest, each process its own robots, episodes and shards; process 0's first shard is the
    single-process run's (same key, same robots)."""
    import socket
    reference, _ = tiny_dataset
    out = tmp_path / "two"
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    env = dict(os.environ)          # the suite's XLA flags and compilation cache (conftest)
    processes = [subprocess.Popen(_command(out) + [
        "--processes", "2", "--process-id", str(i), "--coordinator", f"localhost:{port}"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in processes:
        stdout, stderr = p.communicate(timeout=900)
        assert p.returncode == 0, stderr[-2000:]
        assert "of 2)" in stdout
    manifest = dataset.read_manifest(str(out))
    assert manifest["processes"] == 2 and manifest["trees"] >= TREES
    assert set(manifest["states"]) == {"0", "1"}
    by_process = {0: [], 1: []}
    for entry in manifest["shards"]:
        by_process[entry["process"]].append(dataset.load_shard(str(out), entry))
    assert by_process[0] and by_process[1]
    robots = {p: set(np.concatenate([a["robot"] for a in shards]).tolist())
              for p, shards in by_process.items()}
    assert robots == {0: {0, 1}, 1: {2, 3}}
    episodes = [set(np.concatenate([a["episode"] for a in by_process[p]]).tolist())
                for p in (0, 1)]
    assert not episodes[0] & episodes[1]
    first = dataset.load_shard(str(reference), dataset.read_manifest(str(reference))["shards"][0])
    for name in dataset.TREE_ARRAYS + dataset.NODE_ARRAYS:
        np.testing.assert_array_equal(by_process[0][0][name], first[name], err_msg=name)
    assert dataset.TreeDataset(str(out)).trees == manifest["trees"]
