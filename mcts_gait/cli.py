"""The ``mcts-gait`` command line: ``run`` (closed-loop walking), ``bench qp``, ``bench planner``.
"""

from __future__ import annotations

import argparse
import os
import sys


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mcts-gait", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    bench = commands.add_parser("bench", help="benchmarks that print figures (and write JSON)")
    which = bench.add_subparsers(dest="benchmark", required=True)
    qp = which.add_parser("qp", help="batched MPC QP solver against OSQP")
    qp.add_argument("--device", choices=("cpu", "gpu"), default=None,
                    help="JAX platform (default: JAX's choice)")
    qp.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    qp.add_argument("--config", metavar="YAML", help="robot/mpc/solver config (default: built-in)")
    qp.add_argument("--batch", type=int, nargs="+", default=[1, 120, 1920, 7680],
                    help="batch sizes (default: 1 120 1920 7680)")
    qp.add_argument("--repeats", type=int, default=5, help="timed repeats per batch size")
    qp.add_argument("--osqp-count", type=int, default=480,
                    help="QPs per batch also solved by OSQP (its rate is per QP)")
    qp.add_argument("--exact-count", type=int, default=480,
                    help="rollouts per batch also solved with their exact per-rollout QP")
    planner = which.add_parser("planner", help="MCTS plan times: vanilla, M=5, hybrid")
    planner.add_argument("--device", choices=("cpu", "gpu"), default=None,
                         help="JAX platform (default: JAX's choice)")
    planner.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    planner.add_argument("--config", metavar="YAML",
                         help="robot/mpc/solver config (default: built-in)")
    planner.add_argument("--repeats", type=int, default=10, help="timed plans per case")
    planner.add_argument("--budget", type=float, default=0.08,
                         help="wall-clock budget of the budgeted search [s]")
    planner.add_argument("--cases", nargs="+", default=["a", "b", "c"], choices=["a", "b", "c"],
                         help="a: vanilla M=120, b: M=5, c: hybrid M=5 + MLP")
    planner.add_argument("--roots", nargs="+", default=["walking", "pushed"],
                         choices=["walking", "pushed"])
    run = commands.add_parser("run", help="closed-loop walking in MuJoCo (the demo)")
    run.add_argument("--config", metavar="YAML", help="run config (default: configs/demo.yaml)")
    run.add_argument("--planner", choices=("mcts", "trot"), help="gait source (sim.gait)")
    run.add_argument("--duration", type=float, help="simulated seconds (sim.duration)")
    run.add_argument("--out", default=os.path.join("runs", "latest"),
                     help="folder for metrics.json, figures and the video (default: runs/latest)")
    run.add_argument("--video", action="store_true", help="render an MP4 off-screen")
    run.add_argument("--viewer", action="store_true", help="open MuJoCo's interactive viewer")
    run.add_argument("--seed", type=int, default=0, help="planner random seed")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override one config key, e.g. --set sim.trot_frequency=2.0")
    run.add_argument("--device", choices=("cpu", "gpu"), default=None,
                     help="JAX platform (default: JAX's choice)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


# XLA's CPU backend hands reductions and element-wise work to YNNPACK by default, whose fixed
# cost per call dominates small batches (the control loop's single QP: about 3x slower); keep it
# for matrix products only. Only applied when the process has not set XLA_FLAGS itself.
CPU_XLA_FLAGS = "--xla_cpu_experimental_ynn_fusion_type=individual_dot"


def _select_device(device: str | None) -> None:
    """Must run before JAX is imported."""
    if device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    elif device == "gpu":
        os.environ["JAX_PLATFORMS"] = "cuda"
    os.environ.setdefault("XLA_FLAGS", CPU_XLA_FLAGS)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    _select_device(getattr(args, "device", None))
    if getattr(args, "video", False) and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")      # before MuJoCo is imported
    if args.command == "run":
        from mcts_gait import run
        from mpc_jax.config import ConfigError
        from sim.robot import ModelError
        try:
            run.main(args)
        except (ConfigError, ModelError) as err:
            print(f"mcts-gait run: {err}", file=sys.stderr)
            return 2
    if args.command == "bench" and args.benchmark == "qp":
        from mcts_gait import bench_qp
        bench_qp.main(args)
    elif args.command == "bench" and args.benchmark == "planner":
        from mcts_gait import bench_planner
        bench_planner.main(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
