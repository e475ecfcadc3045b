"""``mcts-gait generate`` and ``mcts-gait dataset``: write a tree dataset on MJX, inspect one."""

from __future__ import annotations

import json
import os

from train import dataset
from train.generate import GenerateConfig, generate


def main(args, config: GenerateConfig) -> int:
    """Generates (or continues) the dataset of ``args.out``; prints its summary as JSON."""
    import jax
    from tqdm import tqdm
    done = 0
    if os.path.isfile(os.path.join(args.out, "manifest.json")):
        done = dataset.read_manifest(args.out)["trees"]
    devices = jax.local_devices()
    where = f" (process {args.process_id} of {args.processes})" if args.processes > 1 else ""
    print(f"generate{where}: {args.robots} robots on {len(devices)} {devices[0].platform} "
          f"device(s), "
          f"M = {config.planner.rollouts}, dt = {config.planner.tree_dt} s → {args.out}"
          + (f" (continuing: {done} trees)" if done else ""), flush=True)
    bar = None if args.no_progress else tqdm(total=args.trees, initial=min(done, args.trees),
                                             unit="tree", desc="trees")

    def on_round(trees: int, seconds: float) -> None:
        if bar is not None:
            bar.update(trees)
            bar.set_postfix(round_s=f"{seconds:.2f}")

    try:
        result = generate(config, robots=args.robots, trees=args.trees, out=args.out,
                          seed=args.seed, on_round=on_round)
    finally:
        if bar is not None:
            bar.close()
    summary = dataset.summary(args.out)
    summary["seconds_this_run"] = round(result["seconds"], 1)
    print(json.dumps(summary, indent=1))
    return 0


def show(folder: str) -> int:
    """Prints a dataset's summary as JSON; exit code 1 if a shard is damaged."""
    summary = dataset.summary(folder)
    print(json.dumps(summary, indent=1))
    return 1 if summary["damaged"] else 0
