"""``mcts-gait train``: fit the value function (or the action policy) on tree datasets, with a
progress bar per epoch."""

from __future__ import annotations

import json
import os

from train.dataset import TreeDataset
from train.train import TrainConfig, fit


def main(args, config: TrainConfig) -> int:
    from tqdm import tqdm
    data = TreeDataset(args.data)
    what = "value function" if config.model == "vf" else "action policy"
    print(f"train the {what}: {data.trees} trees, {data.nodes} nodes from {len(data.folders)} "
          f"dataset(s) → {args.out}", flush=True)
    bar = None if args.no_progress else tqdm(total=config.epochs, unit="epoch", desc="epochs")
    resumed = args.resume and os.path.isdir(os.path.join(args.out, "latest"))

    def on_epoch(row: dict) -> None:
        if bar is not None:
            bar.update(1)
            if config.model == "vf":
                bar.set_postfix(train=f"{row['train_loss']:.3g}",
                                val_rmse=f"{row['val_rmse']:.3g}", r2=f"{row['val_r2']:.2f}")
            else:
                bar.set_postfix(train=f"{row['train_loss']:.3g}", val=f"{row['val_loss']:.3g}",
                                accuracy=f"{row['val_accuracy']:.2f}")

    if bar is not None and resumed:
        from train.train import _read_meta
        bar.update(_read_meta(os.path.join(args.out, "latest"))[2]["epoch"] + 1)
    try:
        last = fit(config, data, args.out, resume=args.resume, on_epoch=on_epoch)
    finally:
        if bar is not None:
            bar.close()
    print(json.dumps({"out": os.path.abspath(args.out), "best": os.path.join(
        os.path.abspath(args.out), "best"), **last}, indent=1))
    return 0
