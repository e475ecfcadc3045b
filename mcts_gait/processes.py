"""Independent ``mcts-gait run`` processes, ``jobs`` at a time (soaks, experiments)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Sequence


def run_command(out: str, planner: str | None, overrides: Sequence[str],
                duration: float | None = None, checkpoint: str | None = None,
                seed: int = 0, device: str | None = None,
                compile_cache: str | None = None) -> list[str]:
    """The ``mcts-gait run`` command line of one run writing into ``out`` (on JAX's default
    device unless ``device``, 'cpu' or 'gpu', is given; with its ``--compile-cache`` if
    given)."""
    command = [sys.executable, "-m", "mcts_gait.cli", "run", "--out", out, "--no-progress",
               "--seed", str(seed)]
    if device is not None:
        command += ["--device", device]
    if compile_cache is not None:
        command += ["--compile-cache", compile_cache]
    if planner is not None:
        command += ["--planner", planner]
    if checkpoint is not None:
        command += ["--checkpoint", checkpoint]
    if duration is not None:
        command += ["--duration", str(duration)]
    for item in overrides:
        command += ["--set", item]
    return command


def run_all(runs: Sequence[tuple[str, list[str], str]], jobs: int) -> list[str]:
    """Runs every (name, command, folder), each its own process with its output in
    ``folder/run.txt``, at most ``jobs`` at once; returns the names of those that failed."""
    pending, running, failed = list(runs), [], []
    start = time.perf_counter()
    while pending or running:
        while pending and len(running) < jobs:
            name, command, folder = pending.pop(0)
            os.makedirs(folder, exist_ok=True)
            stdout = open(os.path.join(folder, "run.txt"), "w")
            process = subprocess.Popen(command, stdout=stdout, stderr=subprocess.STDOUT)
            running.append((name, process, stdout))
            print(f"  started {name} (pid {process.pid})", flush=True)
        time.sleep(0.5)
        for entry in list(running):
            name, process, stdout = entry
            if process.poll() is None:
                continue
            stdout.close()
            running.remove(entry)
            print(f"  {name} finished with exit code {process.returncode} after "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
            if process.returncode != 0:
                failed.append(name)
    return failed
