"""``mcts-gait run``: one closed-loop walk in MuJoCo; writes metrics.json and figures.

The same config and seed give the same metrics, wall-clock figures (plan times, ``wall_seconds``)
aside, unless ``sim.realtime`` lets the clock cut plans short.
"""

from __future__ import annotations

import json
import os

from mpc_jax.config import to_dict


def main(args) -> dict:
    from sim import figures, loop, metrics
    from sim.config import load_run_config

    overrides = list(args.set or [])
    if args.planner:
        overrides.append(f"sim.gait={args.planner}")
    if args.duration is not None:
        overrides.append(f"sim.duration={args.duration}")
    config = load_run_config(args.config, overrides)
    simulation = loop.Simulation(config, seed=args.seed)
    print(f"compiling the controller{' and the planner' if config.sim.gait == 'mcts' else ''} …",
          flush=True)
    compile_seconds = simulation.warm_up()
    print(f"compiled in {compile_seconds:.1f} s", flush=True)
    watchers = []
    os.makedirs(args.out, exist_ok=True)
    if args.video:
        from sim.video import VideoRecorder
        watchers.append(VideoRecorder(simulation.model, simulation.index.base_body,
                                      os.path.join(args.out, "run.mp4")))
    if args.viewer:
        from sim.video import Viewer
        watchers.append(Viewer(simulation.model, simulation.data, simulation.index.base_body))

    def on_step(sim):
        for watch in watchers:
            watch(sim)

    try:
        log = simulation.run(progress_bar=not args.no_progress,
                             on_step=on_step if watchers else None)
    finally:
        outputs = [w.close() for w in watchers]
    figures_written = figures.write_figures(log, args.out, config.sim.timestep)
    result = metrics.metrics(log, config)
    result.update(seed=args.seed, compile_seconds=compile_seconds,
                  config=to_dict(config))
    path = os.path.join(args.out, "metrics.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
    _summary(result)
    for written in [path, *figures_written, *[o for o in outputs if o]]:
        print(f"wrote {written}")
    return result


def _summary(m: dict) -> None:
    status = f"FELL at {m['fall_time']:.2f} s" if m["fell"] else "no fall"
    print(f"{m['gait']}: {m['duration']:.1f} s simulated in {m['wall_seconds']:.1f} s wall, "
          f"{status}, {m['distance']:.2f} m, mean forward velocity "
          f"{m['mean_forward_velocity']:.3f} m/s")
    print(f"  mean MPC tracking cost {m['mean_tracking_cost']:.3f}, solved "
          f"{100 * m['mpc_solved_fraction']:.1f} % of {m['mpc_solves']} MPC solves")
    if m["pushes"]:
        recovery = (f"{m['mean_recovery_time']:.2f} s" if m["mean_recovery_time"] is not None
                    else "never")
        print(f"  {len(m['pushes'])} pushes: mean peak lateral velocity "
              f"{m['mean_peak_lateral_velocity']:.2f} m/s, mean recovery {recovery} "
              f"({m['recovered_pushes']} recovered)")
    if m["plans"]:
        print(f"  {m['plans']} plans: median {m['plan_ms_median']:.1f} ms, p95 "
              f"{m['plan_ms_p95']:.1f} ms, {m['fallbacks']} fallbacks, {m['timeouts']} over "
              "budget")
