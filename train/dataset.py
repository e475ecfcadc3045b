"""The tree dataset: shards of MCTS trees on disk, a manifest, and a streaming reader.

Layout of a dataset folder (schema version 2)::

    manifest.json              what the folder holds (the commit point of every write)
    manifest.lock              the lock the writing processes take to update the manifest
    shard-PPP-IIIIII.npz       trees of process PPP, shard IIIIII (numpy .npz, uncompressed)
    state-PPP-IIIIII.npz       process PPP's generator state after that shard (to resume),
                               newest only

A shard holds T trees and the N nodes they have together:

========================  ============  ==========================================================
array                     shape, dtype  meaning
========================  ============  ==========================================================
``root_features``         [T, 30] f32   the VF features shared by a tree's nodes (``value``)
``plan``                  [T, H] i8     the planned contact indices (``contact.CONTACTS``)
``status``                [T] i8        the search's status (``search.Status``)
``expansions``            [T] i32       expansions of the search
``robot``                 [T] i32       robot index in the generating batch
``episode``               [T] i64       episode id, unique in the dataset: robot · 2³² + count
``time``                  [T] f32       time in the episode when the tree was planned [s]
``params``                [T, 13] f32   the robot's randomised parameters (``parameter_names``)
``node_offset``           [T + 1] i64   tree t owns nodes node_offset[t] … node_offset[t+1] − 1
``sequence``              [N, H] i8     a node's contact sequence c_1 … c_d, −1 beyond its depth
``target``                [N] f32       P̄_n, the node's mean rollout cost (the VF's target)
``visits``                [N] i32       simulations in the node's subtree
``depth``                 [N] i8        d, the node's depth
========================  ============  ==========================================================

A node's VF input is ``value.node_features(root_features[t], sequence[n])`` (30 + 4H values);
the root itself (no rollouts) is not stored. The manifest lists every shard with its tree and
node counts, its process and the SHA-256 of its bytes, the config (and its hash), seed, batch
size per process, process count, each process's newest state (``states``) and the schema
version. Every file is written to a temporary name and renamed (atomic on POSIX), the manifest
last, so a run killed at any moment leaves a dataset of the shards the manifest lists, and each
process resumes from the state saved with its last shard. Schema 1 (one process, its state under
``state``) is read as schema 2.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import zipfile
from collections.abc import Iterator, Sequence

import jax
import numpy as np

from mcts_jax import value
from mcts_jax.search import Status
from mcts_jax.value import ROOT_FEATURES

SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)           # 1: one process, its state under "state"
FORMAT = "mcts-gait tree dataset"
TREE_ARRAYS = ("root_features", "plan", "status", "expansions", "robot", "episode", "time",
               "params", "node_offset")
NODE_ARRAYS = ("sequence", "target", "visits", "depth")


class DatasetError(ValueError):
    """A dataset folder, manifest or shard is missing, damaged or of another kind."""


def config_hash(config) -> str:
    """SHA-256 (hex, 16 digits) of a config dataclass's canonical JSON."""
    text = json.dumps(dataclasses.asdict(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def episode_id(robot: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Dataset-wide episode ids: robot · 2³² + the robot's episode count."""
    return (np.asarray(robot, np.int64) << 32) + np.asarray(count, np.int64)


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _atomic_write(path: str, write) -> None:
    temporary = path + ".tmp"
    with open(temporary, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def read_manifest(folder: str) -> dict:
    """The manifest of ``folder``; DatasetError when there is none or it is not one."""
    path = os.path.join(folder, "manifest.json")
    if not os.path.isfile(path):
        raise DatasetError(f"{folder} is not a tree dataset: it has no manifest.json")
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read {path}: {err}") from err
    if manifest.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a tree-dataset manifest")
    if manifest.get("schema") not in READABLE_SCHEMAS:
        raise DatasetError(f"{path} has schema version {manifest.get('schema')}; this version "
                           f"of mcts-gait reads versions {', '.join(map(str, READABLE_SCHEMAS))}")
    if manifest["schema"] == 1:                     # read as schema 2: one process
        state = manifest.pop("state")
        manifest.update(processes=1, states={} if state is None else {"0": state})
    return manifest


class DatasetWriter:
    """Writes shards and the manifest of one dataset folder (see the module doc).

    Opening a folder that already holds a dataset continues it: the config hash, seed, batch
    size and process count must match (else DatasetError), and :attr:`resume_state` names this
    process's state file to continue from. Several processes (``process`` 0 … ``processes`` − 1,
    e.g. of ``jax.distributed``) write into one folder: each its own shards and state, the one
    manifest updated under an exclusive file lock (``manifest.lock``; POSIX ``flock``). Shards on
    disk that the manifest does not list (a run killed mid-write) are overwritten."""

    def __init__(self, folder: str, *, config, seed: int, robots: int, depth_limit: int,
                 parameter_names: Sequence[str], process: int = 0, processes: int = 1):
        if not 0 <= process < processes:
            raise ValueError(f"process {process} is not one of {processes} processes")
        self.folder, self.process = folder, process
        os.makedirs(folder, exist_ok=True)
        identity = {"config_hash": config_hash(config), "seed": seed, "robots": robots,
                    "processes": processes}
        fresh = {"format": FORMAT, "schema": SCHEMA_VERSION, **identity,
                 "config": dataclasses.asdict(config), "depth_limit": depth_limit,
                 "feature_size": ROOT_FEATURES + 4 * depth_limit,
                 "parameter_names": list(parameter_names), "shards": [], "trees": 0,
                 "nodes": 0, "rounds": 0, "states": {}}

        def check(manifest):
            if manifest is None:
                return fresh
            for name, wanted in identity.items():
                if manifest[name] != wanted:
                    raise DatasetError(
                        f"{folder} holds a dataset generated with {name} {manifest[name]!r}, "
                        f"not {wanted!r}: use another --out folder (or the same command as "
                        "before to continue it)")
            return manifest
        self._update(check)

    def _update(self, change) -> None:
        """Re-reads the manifest under the folder's lock, applies ``change(manifest or None) ->
        manifest`` and commits the result (atomic rename)."""
        with open(os.path.join(self.folder, "manifest.lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            exists = os.path.isfile(os.path.join(self.folder, "manifest.json"))
            manifest = change(read_manifest(self.folder) if exists else None)
            manifest["schema"] = SCHEMA_VERSION
            text = json.dumps(manifest, indent=1).encode()
            _atomic_write(os.path.join(self.folder, "manifest.json"), lambda f: f.write(text))
            self.manifest = manifest

    @property
    def trees(self) -> int:
        """Trees in the dataset (all processes, as of this writer's last manifest update)."""
        return self.manifest["trees"]

    @property
    def rounds(self) -> int:
        return self.manifest["rounds"]

    @property
    def resume_state(self) -> str | None:
        """Path of this process's generator state to continue from (None: start afresh)."""
        state = self.manifest["states"].get(str(self.process))
        return None if state is None else os.path.join(self.folder, state)

    def write_shard(self, arrays: dict[str, np.ndarray], rounds: int,
                    state: dict[str, np.ndarray]) -> dict:
        """Writes one shard (the tree and node arrays of the module doc) and the generator's
        ``state`` after it, then commits both in the manifest. Returns the shard's entry."""
        missing = set(TREE_ARRAYS + NODE_ARRAYS) - set(arrays)
        if missing:
            raise ValueError(f"a shard needs the arrays {sorted(missing)}")
        index = sum(entry["process"] == self.process for entry in self.manifest["shards"])
        name = f"shard-{self.process:03d}-{index:06d}.npz"
        path = os.path.join(self.folder, name)
        _atomic_write(path, lambda f: np.savez(f, **arrays))
        state_name = f"state-{self.process:03d}-{index:06d}.npz"
        _atomic_write(os.path.join(self.folder, state_name), lambda f: np.savez(f, **state))
        trees, nodes = len(arrays["robot"]), len(arrays["target"])
        entry = {"file": name, "trees": trees, "nodes": nodes, "sha256": _sha256(path),
                 "process": self.process}
        old_state = self.manifest["states"].get(str(self.process))

        def commit(manifest):
            manifest["shards"].append(entry)
            manifest.update(trees=manifest["trees"] + trees, nodes=manifest["nodes"] + nodes,
                            rounds=manifest["rounds"] + rounds)
            manifest["states"][str(self.process)] = state_name
            return manifest
        self._update(commit)
        if old_state is not None and old_state != state_name:
            try:
                os.remove(os.path.join(self.folder, old_state))
            except FileNotFoundError:
                pass
        return entry


def load_shard(folder: str, entry: dict, verify: bool = True) -> dict[str, np.ndarray]:
    """The arrays of one shard; DatasetError naming the file if it is missing, truncated,
    corrupt (its SHA-256 differs from the manifest's) or inconsistent."""
    path = os.path.join(folder, entry["file"])
    if not os.path.isfile(path):
        raise DatasetError(f"shard {path} listed in the manifest is missing")
    if verify and _sha256(path) != entry["sha256"]:
        raise DatasetError(f"shard {path} is damaged: its SHA-256 differs from the manifest's "
                           "(truncated or overwritten)")
    try:
        with np.load(path) as data:
            arrays = {name: data[name] for name in TREE_ARRAYS + NODE_ARRAYS}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
        raise DatasetError(f"shard {path} is damaged: {err}") from err
    if len(arrays["robot"]) != entry["trees"] or len(arrays["target"]) != entry["nodes"] or \
            arrays["node_offset"][-1] != entry["nodes"]:
        raise DatasetError(f"shard {path} does not hold the trees and nodes the manifest says")
    return arrays


def summary(folder: str) -> dict:
    """What ``mcts-gait dataset DIR`` prints: sizes, identity and any damaged shard."""
    manifest = read_manifest(folder)
    damaged, episodes, robots = [], set(), set()
    for entry in manifest["shards"]:
        try:
            arrays = load_shard(folder, entry)
        except DatasetError as err:
            damaged.append({"file": entry["file"], "error": str(err)})
            continue
        episodes.update(arrays["episode"].tolist())
        robots.update(arrays["robot"].tolist())
    return {"folder": os.path.abspath(folder), "schema": manifest["schema"],
            "config_hash": manifest["config_hash"], "seed": manifest["seed"],
            "robots": manifest["robots"], "processes": manifest["processes"],
            "trees": manifest["trees"],
            "nodes": manifest["nodes"], "episodes": len(episodes),
            "robots_with_trees": len(robots), "rounds": manifest["rounds"],
            "shards": len(manifest["shards"]), "depth_limit": manifest["depth_limit"],
            "feature_size": manifest["feature_size"],
            "planner": {k: manifest["config"]["planner"][k]
                        for k in ("tree_dt", "horizon", "rollouts")},
            "damaged": damaged}


def validation_episode(episode: np.ndarray, fraction: float) -> np.ndarray:
    """[...] bool: episodes held out for validation (a fixed hash of the id, so that train and
    validation never share an episode and the split does not depend on the shard order)."""
    mixed = (np.asarray(episode, np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
    return mixed.astype(np.float64) / float(1 << 24) < fraction


@dataclasses.dataclass(frozen=True)
class NodeFilter:
    """Which nodes a reader yields.

    Attributes:
      split: 'train', 'val' or 'all'.
      validation_fraction: share of the episodes held out for validation.
      min_visits: nodes with fewer visits are skipped.
      min_depth, max_depth: depth range kept (max_depth −1: no limit).
    """

    split: str = "train"
    validation_fraction: float = 0.1
    min_visits: int = 1
    min_depth: int = 1
    max_depth: int = -1

    def __post_init__(self):
        if self.split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {self.split!r}")
        if not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError("validation_fraction must lie in [0, 1)")


class TreeDataset:
    """Reads one or several dataset folders (of the same depth limit) as a stream of nodes."""

    def __init__(self, folders: str | Sequence[str]):
        self.folders = [folders] if isinstance(folders, str) else list(folders)
        if not self.folders:
            raise DatasetError("no dataset folder given")
        self.manifests = [read_manifest(f) for f in self.folders]
        depths = {m["depth_limit"] for m in self.manifests}
        if len(depths) > 1:
            raise DatasetError(f"the datasets have different depth limits {sorted(depths)}")
        self.depth_limit = depths.pop()
        self.feature_size = ROOT_FEATURES + 4 * self.depth_limit

    @property
    def trees(self) -> int:
        return sum(m["trees"] for m in self.manifests)

    @property
    def nodes(self) -> int:
        return sum(m["nodes"] for m in self.manifests)

    def shards(self, rng: np.random.Generator | None = None) -> Iterator[dict[str, np.ndarray]]:
        """The shards' arrays one at a time (in a random order with ``rng``); episode ids of
        the i-th folder are offset by i · 2⁵⁶ so that folders never share an episode."""
        entries = [(i, entry) for i, manifest in enumerate(self.manifests)
                   for entry in manifest["shards"]]
        if rng is not None:
            entries = [entries[j] for j in rng.permutation(len(entries))]
        for i, entry in entries:
            arrays = load_shard(self.folders[i], entry)
            arrays["episode"] = arrays["episode"] + (np.int64(i) << np.int64(56))
            yield arrays

    def node_arrays(self, select: NodeFilter = NodeFilter(),
                    rng: np.random.Generator | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Per shard: the selected nodes' ``root`` [n, 30] features, ``sequence`` [n, H],
        ``target``, ``visits``, ``depth`` and ``episode`` (numpy)."""
        for arrays in self.shards(rng):
            counts = np.diff(arrays["node_offset"])
            tree = np.repeat(np.arange(len(counts)), counts)
            keep = (arrays["visits"] >= select.min_visits) & (arrays["depth"] >= select.min_depth)
            if select.max_depth >= 0:
                keep &= arrays["depth"] <= select.max_depth
            if select.split != "all":
                held_out = validation_episode(arrays["episode"][tree],
                                              select.validation_fraction)
                keep &= held_out if select.split == "val" else ~held_out
            tree = tree[keep]
            yield {"root": arrays["root_features"][tree],
                   "sequence": arrays["sequence"][keep].astype(np.int32),
                   "target": arrays["target"][keep], "visits": arrays["visits"][keep],
                   "depth": arrays["depth"][keep].astype(np.int32),
                   "episode": arrays["episode"][tree]}

    def plan_arrays(self, select: NodeFilter = NodeFilter(),
                    rng: np.random.Generator | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Per shard: the action-policy examples of the selected trees (only ``split`` and
        ``validation_fraction`` of ``select`` apply; failed searches are skipped). Each tree
        gives H: for d = 0 … H − 1 the plan's prefix c_1 … c_d as ``sequence`` [n, H] (−1
        beyond d), its next contact c_{d+1} as ``label`` (index into ``contact.CONTACTS``),
        ``depth`` d, ``root`` [n, 30] and ``episode``."""
        horizon = self.depth_limit
        steps = np.arange(horizon)
        for arrays in self.shards(rng):
            keep = arrays["status"] != Status.FAILED
            if select.split != "all":
                held_out = validation_episode(arrays["episode"], select.validation_fraction)
                keep &= held_out if select.split == "val" else ~held_out
            plans = arrays["plan"][keep].astype(np.int32)
            tree = np.repeat(np.arange(len(plans)), horizon)
            depth = np.tile(steps, len(plans)).astype(np.int32)
            yield {"root": arrays["root_features"][keep][tree],
                   "sequence": np.where(steps[None] < depth[:, None], plans[tree], -1),
                   "label": plans[tree, depth], "depth": depth,
                   "episode": arrays["episode"][keep][tree]}

    def batches(self, batch_size: int, select: NodeFilter = NodeFilter(), *,
                examples: str = "value", shuffle: bool = True, seed: int = 0,
                buffer: int = 1 << 18) -> Iterator[dict[str, np.ndarray]]:
        """Fixed-size batches of examples: ``features`` [b, 30 + 4H], ``depth`` [b], ``weight``
        [b] (1, or 0 for the padding of the last batch), and ``target`` [b] (``examples=
        'value'``: the nodes of :meth:`node_arrays`) or ``label`` [b] (``'policy'``: the plan
        prefixes of :meth:`plan_arrays`). With ``shuffle``, shards are visited in a seeded
        random order and examples shuffled within a buffer of ``buffer``."""
        if examples not in ("value", "policy"):
            raise ValueError(f"examples must be 'value' or 'policy', got {examples!r}")
        source = self.node_arrays if examples == "value" else self.plan_arrays
        rng = np.random.default_rng(seed)
        pending: list[dict[str, np.ndarray]] = []
        size = 0

        def emit(parts, final):
            merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            n = len(merged["depth"])
            order = rng.permutation(n) if shuffle else np.arange(n)
            whole = n - n % batch_size
            for start in range(0, whole, batch_size):
                yield _batch(merged, order[start:start + batch_size], batch_size)
            rest = order[whole:]
            if final and len(rest):
                yield _batch(merged, rest, batch_size)
                rest = rest[:0]
            return {k: v[rest] for k, v in merged.items()}

        for arrays in source(select, rng if shuffle else None):
            if not len(arrays["depth"]):
                continue
            pending.append(arrays)
            size += len(arrays["depth"])
            if size >= buffer:
                rest = yield from emit(pending, final=False)
                pending, size = [rest], len(rest["depth"])
        if size:
            yield from emit(pending, final=True)


def features(root: np.ndarray, sequence: np.ndarray) -> np.ndarray:
    """[n, 30 + 4H] VF inputs of nodes (``value.node_features``) as numpy."""
    return np.asarray(jax.vmap(value.node_features)(root, sequence))


def _batch(arrays, index, batch_size):
    count = len(index)
    padded = np.concatenate([index, np.repeat(index[:1], batch_size - count)])
    weight = np.zeros(batch_size, np.float32)
    weight[:count] = 1.0
    batch = {key: arrays[key][padded] for key in ("target", "label", "depth") if key in arrays}
    return {"features": features(arrays["root"][padded], arrays["sequence"][padded]),
            **batch, "weight": weight}
