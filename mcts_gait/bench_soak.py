"""``mcts-gait bench soak``: long pushed runs, checked for flat memory, NaN, fallbacks and falls.

Each gait source (trot; MCTS with the demo's M = 5) walks ``--duration`` simulated seconds at
0.3 m/s under the demo's pushes (150 N × 100 ms every 3 s), each run its own ``mcts-gait run``
process (``--jobs`` at a time). From each run's streamed log: the resident memory at 1, 5 and 10
simulated minutes (and its growth from the first minute to the end), non-finite states, forces and
plans, fallbacks, MPC solve failures, and falls. Writes ``soak.json`` under ``--out``.
"""

from __future__ import annotations

import json
import os

import numpy as np

from mcts_gait.processes import run_all, run_command

MARKS = (60.0, 300.0, 600.0)          # simulated seconds


def _memory_at(health: dict, mark: float) -> float | None:
    """Resident memory [MB] at ``mark`` simulated seconds: the last record within the second
    before it (records come once per simulated second; a 600 s run's last is at 599 s)."""
    near = np.flatnonzero((health["time"] <= mark + 1e-6) & (health["time"] > mark - 1.0 - 1e-6))
    return float(health["rss_mb"][near[-1]]) if near.size else None


def summarise(folder: str) -> dict:
    """The soak figures of one finished run folder."""
    from sim.log import LogReader
    log = LogReader(os.path.join(folder, "log"))
    with open(os.path.join(folder, "metrics.json")) as f:
        metrics = json.load(f)
    health = log.read("health")
    row = {"gait": metrics["gait"], "duration": metrics["duration"],
           "wall_seconds": metrics["wall_seconds"]}
    for mark in MARKS:
        row[f"rss_mb_at_{mark:g}s"] = _memory_at(health, mark)
    first = _memory_at(health, MARKS[0])
    row["rss_growth_mb"] = (float(health["rss_mb"][-1]) - first) if first is not None else None
    row["max_rss_mb"] = metrics["max_rss_mb"]
    for key in ("fell", "fall_time", "interrupted", "fallbacks", "mpc_failures",
                "mpc_solved_fraction", "nonfinite_states", "nonfinite_forces", "nonfinite_plans",
                "plans", "mean_tracking_cost", "mean_recovery_time", "recovered_pushes"):
        row[key] = metrics[key]
    row["pushes"] = len(metrics["pushes"])
    return row


def main(args) -> int:
    overrides = list(args.set or [])
    runs = [(planner, run_command(os.path.join(args.out, planner), planner, overrides,
                                  args.duration), os.path.join(args.out, planner))
            for planner in args.planners]
    print(f"soak: {len(runs)} runs of {args.duration:g} simulated s, {args.jobs} at a time "
          f"(logs under {args.out})", flush=True)
    failed = run_all(runs, args.jobs)
    rows = [summarise(os.path.join(args.out, p)) for p in args.planners if p not in failed]
    marks = " ".join(f"{'RSS@' + format(m / 60, 'g') + 'min':>10}" for m in MARKS)
    print(f"{'gait':<6} {'sim s':>6} {'wall s':>7} {marks} {'growth':>7} {'fell':>5} "
          f"{'fallbk':>6} {'MPC fail':>8} {'NaN st/f/p':>11} {'pushes':>6} {'recov':>6}")
    for r in rows:
        memory = " ".join(f"{r[f'rss_mb_at_{m:g}s']:>8.0f}MB" if r[f"rss_mb_at_{m:g}s"]
                          is not None else f"{'-':>10}" for m in MARKS)
        growth = f"{r['rss_growth_mb']:>5.0f}MB" if r["rss_growth_mb"] is not None else "-"
        print(f"{r['gait']:<6} {r['duration']:>6.0f} {r['wall_seconds']:>7.0f} {memory} "
              f"{growth:>7} {str(r['fell']):>5} {r['fallbacks']:>6} {r['mpc_failures']:>8} "
              f"{r['nonfinite_states']:>3}/{r['nonfinite_forces']}/{r['nonfinite_plans']:<5} "
              f"{r['pushes']:>6} {r['recovered_pushes']:>6}")
    path = os.path.join(args.out, "soak.json")
    with open(path, "w") as f:
        json.dump({"duration": args.duration, "overrides": overrides, "runs": rows,
                   "failed": failed}, f, indent=2)
    print(f"wrote {path}")
    return 1 if failed else 0
