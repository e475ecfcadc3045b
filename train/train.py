"""Training the networks on a tree dataset (Flax NNX + Optax, checkpoints with Orbax).

``fit(config, data, out)`` trains, by ``config.model``,

- 'vf': :class:`train.model.ValueNetwork` to predict P̄_n from a node's features (30 + 4H
  values, ``value.node_features``) with a weighted mean-squared error on standardised targets;
- 'ap': :class:`train.model.PolicyNetwork` to predict the planner's next contact from the
  features of every prefix of its plan (``TreeDataset.plan_arrays``) with a cross-entropy;

inputs (and VF targets) are standardised with statistics of the training split, stored in the
network (``input_mean`` …) and so in every checkpoint. Optax: gradient clipping, AdamW, linear
warm-up then cosine decay. After every epoch: validation on held-out *episodes* (VF: MSE, R²,
RMSE per depth; AP: cross-entropy, accuracy, top-3, accuracy per depth), a row of
``metrics.csv`` and Orbax checkpoints in ``out/latest`` (to resume) and ``out/best`` (lowest
validation loss); the loss-curve PNG at the end of the call (also an interrupted one). The
data order and dropout of epoch e are seeded by (seed, e), so a run resumed from ``latest`` ends
with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx

from train.dataset import NodeFilter, TreeDataset
from train.model import NETWORKS, PolicyNetwork, ValueNetwork, network_function

CHECKPOINT_FORMAT = "mcts-gait value function"     # (the AP's too: the model is in its meta)


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged, or of another architecture."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Attributes:
      model: 'vf' (value function) or 'ap' (action policy).
      hidden, layers, dropout: the MLP (paper: 3 × 512, batch norm, dropout, ReLU).
      batch_size: nodes per step.
      epochs: passes over the training split.
      learning_rate: peak learning rate (after warm-up); cosine decay to 1 % by the end.
      warmup_steps: linear warm-up steps.
      weight_decay: AdamW's decoupled weight decay.
      clip_norm: global gradient-norm clip.
      validation_fraction: share of the episodes held out.
      min_visits: nodes with fewer visits are not used.
      seed: data order, dropout and initialisation.
    """

    model: str = "vf"
    hidden: int = 512
    layers: int = 3
    dropout: float = 0.1
    batch_size: int = 512
    epochs: int = 30
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    validation_fraction: float = 0.1
    min_visits: int = 1
    seed: int = 0

    def __post_init__(self):
        if self.model not in NETWORKS:
            raise ValueError(f"train.model must be one of {sorted(NETWORKS)}, got {self.model!r}")
        for name in ("hidden", "layers", "batch_size", "epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be at least 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("train.dropout must lie in [0, 1)")

    def architecture(self, features: int) -> dict:
        return {"model": self.model, "features": features, "hidden": self.hidden,
                "layers": self.layers, "dropout": self.dropout}

    @property
    def examples(self) -> str:
        """What the dataset reader yields for this model (``TreeDataset.batches``)."""
        return "value" if self.model == "vf" else "policy"


def _filters(config: TrainConfig) -> tuple[NodeFilter, NodeFilter]:
    common = dict(validation_fraction=config.validation_fraction, min_visits=config.min_visits)
    return NodeFilter(split="train", **common), NodeFilter(split="val", **common)


def statistics(data: TreeDataset, select: NodeFilter,
               examples: str = "value") -> dict[str, np.ndarray]:
    """Mean and standard deviation of the features (and the VF target) over the selected
    examples (one streaming pass); a constant feature gets scale 1."""
    count, total, squares, t_sum, t_squares = 0, 0.0, 0.0, 0.0, 0.0
    for batch in data.batches(4096, select, examples=examples, shuffle=False):
        w = batch["weight"][:, None]
        total = total + (batch["features"] * w).sum(0)
        squares = squares + (batch["features"] ** 2 * w).sum(0)
        if examples == "value":
            t_sum += float((batch["target"] * batch["weight"]).sum())
            t_squares += float((batch["target"] ** 2 * batch["weight"]).sum())
        count += int(batch["weight"].sum())
    if count < 2:
        raise ValueError(f"the training split has {count} examples: generate more trees")
    mean = total / count
    scale = np.sqrt(np.maximum(squares / count - mean**2, 0.0))
    t_mean = t_sum / count
    t_scale = np.sqrt(max(t_squares / count - t_mean**2, 1e-12))
    return {"input_mean": mean.astype(np.float32),
            "input_scale": np.where(scale > 1e-6, scale, 1.0).astype(np.float32),
            "output_mean": np.float32(t_mean), "output_scale": np.float32(t_scale),
            "nodes": count}


def build(config: TrainConfig, features: int) -> ValueNetwork | PolicyNetwork:
    return NETWORKS[config.model](features, hidden=config.hidden, layers=config.layers,
                                  dropout=config.dropout, rngs=nnx.Rngs(config.seed))


def _optimizer(model: ValueNetwork | PolicyNetwork, config: TrainConfig,
               steps: int) -> nnx.Optimizer:
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, config.learning_rate, min(config.warmup_steps, max(steps // 2, 1)),
        max(steps, 2), end_value=config.learning_rate * 0.01)
    transform = optax.chain(optax.clip_by_global_norm(config.clip_norm),
                            optax.adamw(schedule, weight_decay=config.weight_decay))
    return nnx.Optimizer(model, transform, wrt=nnx.Param)


def _loss(model, batch):
    """VF: the mean squared error of standardised targets; AP: the cross-entropy of the
    planner's next contact (both weighted by ``batch['weight']``)."""
    if isinstance(model, PolicyNetwork):
        per_example = optax.softmax_cross_entropy_with_integer_labels(model(batch["features"]),
                                                                      batch["label"])
    else:
        per_example = ((model(batch["features"]) - batch["target"]) / model.output_scale[...])**2
    return jnp.sum(batch["weight"] * per_example) / jnp.maximum(jnp.sum(batch["weight"]), 1.0)


@nnx.jit
def _train_step(model: ValueNetwork | PolicyNetwork, optimizer: nnx.Optimizer,
                batch) -> jax.Array:
    loss, grads = nnx.value_and_grad(_loss)(model, batch)
    optimizer.update(model, grads)
    return loss


@nnx.jit
def _predict(model: ValueNetwork | PolicyNetwork, features: jax.Array) -> jax.Array:
    return model(features)


def evaluate(model: ValueNetwork | PolicyNetwork, data: TreeDataset, select: NodeFilter,
             batch_size: int = 4096) -> dict:
    """Validation figures, with ``loss`` the one the best checkpoint is chosen by. VF: MSE
    (= loss) and RMSE [cost units], R², RMSE per depth, node count. AP: cross-entropy (= loss),
    accuracy and top-3 accuracy of the next contact, accuracy per depth (depth 0: the first
    contact, the one the control loop applies), example count."""
    policy = isinstance(model, PolicyNetwork)
    model.eval()
    outputs, wanted, depths = [], [], []
    for batch in data.batches(batch_size, select, examples="policy" if policy else "value",
                              shuffle=False):
        keep = batch["weight"] > 0
        outputs.append(np.asarray(_predict(model, jnp.asarray(batch["features"])))[keep])
        wanted.append(batch["label" if policy else "target"][keep])
        depths.append(batch["depth"][keep])
    model.train()
    if not outputs:
        return {"nodes": 0, "loss": float("nan"), "mse": float("nan"), "rmse": float("nan"),
                "r2": float("nan"), "rmse_per_depth": {}, "accuracy": float("nan"),
                "top3": float("nan"), "accuracy_per_depth": {}}
    output, wanted, depth = map(np.concatenate, (outputs, wanted, depths))
    if policy:
        logits = output - output.max(axis=1, keepdims=True)
        log_p = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
        cross_entropy = float(-np.mean(log_p[np.arange(len(wanted)), wanted]))
        ranked = np.argsort(-output, axis=1)
        hit = ranked[:, 0] == wanted
        return {"nodes": int(len(wanted)), "loss": cross_entropy, "accuracy": float(hit.mean()),
                "top3": float(np.mean(np.any(ranked[:, :3] == wanted[:, None], axis=1))),
                "accuracy_per_depth": {int(d): float(hit[depth == d].mean())
                                       for d in np.unique(depth)}}
    error = output - wanted
    mse = float(np.mean(error**2))
    variance = float(np.var(wanted))
    return {"nodes": int(len(error)), "loss": mse, "mse": mse, "rmse": float(np.sqrt(mse)),
            "r2": 1.0 - mse / variance if variance > 0 else float("nan"),
            "rmse_per_depth": {int(d): float(np.sqrt(np.mean(error[depth == d] ** 2)))
                               for d in np.unique(depth)}}


def _row(epoch: int, train_loss: float, validation: dict, policy: bool) -> dict:
    """One row of ``metrics.csv`` (and of the checkpoint's history)."""
    row = {"epoch": epoch, "train_loss": train_loss, "val_loss": validation["loss"],
           "val_nodes": validation["nodes"]}
    names = (("accuracy", "top3", "accuracy_per_depth") if policy
             else ("mse", "rmse", "r2", "rmse_per_depth"))
    return {**row, **{f"val_{name}": validation.get(name, float("nan")) for name in names}}


def _manager(folder: str) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(os.path.abspath(folder),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=1,
                                                                      create=True))


def _weights(model: ValueNetwork):
    return nnx.state(model, nnx.Not(nnx.RngState))


def save(folder: str, step: int, model: ValueNetwork, optimizer: nnx.Optimizer | None,
         meta: dict) -> None:
    """An Orbax checkpoint of the weights (normalisation included), the optimizer state and the
    metadata (format, architecture, config, epoch, metrics)."""
    items = {"weights": ocp.args.StandardSave(nnx.to_pure_dict(_weights(model))),
             "meta": ocp.args.JsonSave({"format": CHECKPOINT_FORMAT, **meta})}
    if optimizer is not None:
        items["optimizer"] = ocp.args.StandardSave(nnx.to_pure_dict(nnx.state(optimizer)))
    manager = _manager(folder)
    manager.save(step, args=ocp.args.Composite(**items), force=True)
    manager.wait_until_finished()
    manager.close()


def _read_meta(folder: str) -> tuple[ocp.CheckpointManager, int, dict]:
    if not os.path.isdir(folder):
        raise CheckpointError(f"no checkpoint at {folder}")
    manager = _manager(folder)
    step = manager.latest_step()
    if step is None:
        raise CheckpointError(f"{folder} holds no checkpoint")
    try:
        meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as err:                  # Orbax raises many kinds for damaged files
        raise CheckpointError(f"cannot read the checkpoint in {folder}: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{folder} is not a mcts-gait value-function checkpoint")
    return manager, step, meta


def _kind(architecture: dict) -> str:
    return architecture.get("model", "vf")         # checkpoints before the AP: value functions


def restore(folder: str, model: ValueNetwork | PolicyNetwork,
            optimizer: nnx.Optimizer | None = None) -> dict:
    """Loads a checkpoint into ``model`` (and ``optimizer``); returns its metadata. Raises
    CheckpointError if it is missing, damaged, or of another architecture than ``model``."""
    manager, step, meta = _read_meta(folder)
    expected = {"model": "ap" if isinstance(model, PolicyNetwork) else "vf",
                "features": model.input_mean[...].shape[0], "hidden": model.output.in_features,
                "layers": len(model.hidden)}
    found = {k: meta["architecture"].get(k) for k in expected}
    found["model"] = _kind(meta["architecture"])
    if found != expected:
        raise CheckpointError(f"{folder} holds a network of architecture {found}, not "
                              f"{expected}")
    items = {"weights": ocp.args.StandardRestore(nnx.to_pure_dict(_weights(model)))}
    if optimizer is not None:
        items["optimizer"] = ocp.args.StandardRestore(nnx.to_pure_dict(nnx.state(optimizer)))
    try:
        restored = manager.restore(step, args=ocp.args.Composite(**items))
    except Exception as err:
        raise CheckpointError(f"the checkpoint in {folder} is damaged: {err}") from err
    finally:
        manager.close()
    weights = _weights(model)
    nnx.replace_by_pure_dict(weights, restored["weights"])
    nnx.update(model, weights)
    if optimizer is not None:
        opt_state = nnx.state(optimizer)
        nnx.replace_by_pure_dict(opt_state, restored["optimizer"])
        nnx.update(optimizer, opt_state)
    return meta


def load(folder: str, model: str | None = None) -> tuple[ValueNetwork | PolicyNetwork, dict]:
    """The network of a checkpoint (in evaluation mode) and its metadata; with ``model``
    ('vf' or 'ap') CheckpointError unless the checkpoint holds that kind of network."""
    _, _, meta = _read_meta(folder)
    arch = meta["architecture"]
    kind = _kind(arch)
    if model is not None and kind != model:
        names = {"vf": "a value function", "ap": "an action policy"}
        raise CheckpointError(f"{folder} holds {names.get(kind, kind)}, not {names[model]}")
    model = NETWORKS[kind](arch["features"], hidden=arch["hidden"], layers=arch["layers"],
                           dropout=arch["dropout"], rngs=nnx.Rngs(0))
    restore(folder, model)
    model.eval()
    return model, meta


def load_for_planner(folder: str, model: str, depth_limit: int):
    """(function, params) of the checkpoint's network for the planner (``network_function``:
    the VF's costs or the AP's logits); CheckpointError unless it holds a network of ``model``
    ('vf' or 'ap') trained on trees of depth ``depth_limit`` (the planner's H)."""
    network, meta = load(folder, model)
    if meta["depth_limit"] != depth_limit:
        raise CheckpointError(f"{folder} was trained on trees of depth {meta['depth_limit']}, "
                              f"the planner's depth is {depth_limit}")
    return network_function(network)


def fit(config: TrainConfig, data: TreeDataset, out: str, *, resume: bool = False,
        on_epoch: Callable[[dict], None] | None = None,
        stop_after_epochs: int | None = None) -> dict:
    """Trains (or, with ``resume``, continues from ``out/latest``); returns the last epoch's
    metrics row. ``stop_after_epochs`` ends this call early (for tests)."""
    train_filter, val_filter = _filters(config)
    stats = statistics(data, train_filter, config.examples)
    steps_per_epoch = max(1, -(-stats["nodes"] // config.batch_size))
    model = build(config, data.feature_size)
    policy = config.model == "ap"
    for name in ("input_mean", "input_scale") + (() if policy else ("output_mean",
                                                                      "output_scale")):
        getattr(model, name)[...] = jnp.asarray(stats[name])
    optimizer = _optimizer(model, config, steps_per_epoch * config.epochs)
    os.makedirs(out, exist_ok=True)
    latest, best = os.path.join(out, "latest"), os.path.join(out, "best")
    first_epoch, best_loss, rows = 0, float("inf"), []
    if resume and os.path.isdir(latest):
        meta = restore(latest, model, optimizer)
        first_epoch, best_loss, rows = meta["epoch"] + 1, meta["best_val_loss"], meta["history"]
    meta_base = {"architecture": config.architecture(data.feature_size),
                 "config": dataclasses.asdict(config), "depth_limit": data.depth_limit,
                 "dataset": {"folders": [os.path.abspath(f) for f in data.folders],
                             "trees": data.trees, "nodes": data.nodes,
                             "train_nodes": stats["nodes"]}}
    done = 0
    try:
        for epoch in range(first_epoch, config.epochs):
            if stop_after_epochs is not None and done >= stop_after_epochs:
                break
            nnx.reseed(model, default=config.seed * 100_003 + epoch)
            model.train()
            losses = []
            for batch in data.batches(config.batch_size, train_filter, examples=config.examples,
                                      shuffle=True, seed=config.seed * 100_003 + epoch):
                losses.append(float(_train_step(model, optimizer,
                                                {k: jnp.asarray(v) for k, v in batch.items()
                                                 if k != "depth"})))
            validation = evaluate(model, data, val_filter)
            row = _row(epoch, float(np.mean(losses)), validation, policy)
            rows.append(row)
            improved = validation["loss"] < best_loss or not np.isfinite(best_loss)
            best_loss = min(best_loss, validation["loss"]) if np.isfinite(validation["loss"]) \
                else best_loss
            meta = {**meta_base, "epoch": epoch, "best_val_loss": best_loss, "history": rows}
            if improved:
                save(best, epoch, model, None, meta)
            save(latest, epoch, model, optimizer, meta)
            write_metrics(rows, out)
            if on_epoch is not None:
                on_epoch(row)
            done += 1
    finally:
        if rows:        # the loss curve once a call, also when it is interrupted
            plot_losses(rows, out)
    return rows[-1] if rows else {}


def write_metrics(rows: list[dict], out: str) -> None:
    """``metrics.csv`` of the epochs so far (written after every epoch)."""
    columns = list(rows[0])
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([json.dumps(row[c]) if isinstance(row[c], dict) else row[c]
                             for c in columns])


def plot_losses(rows: list[dict], out: str) -> None:
    """``loss.png``: the training and validation losses of the epochs so far (drawn once a
    ``fit`` call, at its end: a figure costs more than a small epoch)."""
    policy = "val_accuracy" in rows[0]
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axis = plt.subplots(figsize=(5, 3.2))
    epochs = [r["epoch"] for r in rows]
    axis.plot(epochs, [r["train_loss"] for r in rows],
              label="train (cross-entropy)" if policy else "train (standardised MSE)")
    axis.plot(epochs, [r["val_loss"] for r in rows],
              label="validation cross-entropy" if policy else "validation MSE [cost²]")
    axis.set_yscale("log")
    axis.set_xlabel("epoch")
    axis.legend()
    figure.tight_layout()
    figure.savefig(os.path.join(out, "loss.png"), dpi=110)
    plt.close(figure)
