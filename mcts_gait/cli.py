"""The ``mcts-gait`` command line: ``run`` (closed-loop walking), ``generate`` (a tree dataset on
MJX), ``dataset`` (inspect one), ``bench qp``, ``bench planner``, ``bench generate``, ``bench all``
(every GPU figure in one process), ``bench soak`` (long runs).

Everything a user passes is checked before JAX compiles anything: a bad value ends the command
with one line on stderr and exit code 2. Ctrl-C (or SIGTERM) ends it with one line and exit code
130: at once while JAX compiles (XLA cannot be interrupted from Python, and unwinding through it
crashed), and after writing what it has while a run simulates.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import sys
import threading
from contextlib import contextmanager

from mcts_gait import __version__, config_path, shipped_configs

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    """A bad input, reported as one line with exit code 2."""


def _integer(minimum: int):
    """An argparse type: an integer of at least ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value
    return parse


_positive_int, _non_negative_int = _integer(1), _integer(0)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and ``mcts-gait run --help`` for more)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", choices=("cpu", "gpu"), default=None,
                        help="JAX platform (default: JAX's choice)")


def _compile_cache_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--compile-cache", metavar="DIR",
                        help="persistent JAX compilation cache: a later command that compiles "
                             "the same programs loads them from DIR instead (default: "
                             "$JAX_COMPILATION_CACHE_DIR, else ~/.cache/mcts-gait/jax; "
                             "'none': off)")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mcts-gait", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"mcts-gait {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    bench = commands.add_parser("bench", help="benchmarks that print figures (and write JSON)")
    which = bench.add_subparsers(dest="benchmark", required=True)
    qp = which.add_parser("qp", help="batched MPC QP solver against OSQP")
    _device_argument(qp)
    qp.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    qp.add_argument("--config", metavar="YAML", help="robot/mpc/solver config (default: built-in)")
    qp.add_argument("--batch", type=_positive_int, nargs="+", default=[1, 120, 1920, 7680],
                    help="batch sizes (default: 1 120 1920 7680)")
    qp.add_argument("--repeats", type=_positive_int, default=5,
                    help="timed repeats per batch size (rounds of one solve of ours, then "
                         "OSQP's; the ratio is the rounds' median)")
    qp.add_argument("--osqp-count", type=_positive_int, default=480,
                    help="QPs per batch also solved by OSQP in each round (its rate is per QP)")
    qp.add_argument("--exact-count", type=_positive_int, default=480,
                    help="rollouts per batch also solved with their exact per-rollout QP")
    qp.add_argument("--breakdown", action="store_true",
                    help="also: where each batch's time goes (setup, per-iteration time and the "
                         "memory traffic it implies, stragglers)")
    qp.add_argument("--profile", action="store_true",
                    help="also: each batch's solve traced with jax.profiler, its kernels' runs "
                         "and device time (a GPU; a CPU has no device plane to read)")
    qp.add_argument("--dense-a", action="store_true",
                    help="also: batch 1920 with A dense (under jit, numpy) and block-diagonal")
    qp.add_argument("--warm-start", action="store_true",
                    help="also: one expansion's rollouts cold and warm-started from the parent")
    qp.add_argument("--precisions", nargs="+", metavar="NAME",
                    help="also: the batches solved with each matmul precision (solver."
                         "matmul_precision: highest, default, or a jax.lax.DotAlgorithmPreset "
                         "name such as BF16_BF16_F32_X3), P̃ against a float64 solve")
    planner = which.add_parser("planner", help="MCTS plan times: vanilla, M=5, hybrid")
    _device_argument(planner)
    planner.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    planner.add_argument("--config", metavar="YAML",
                         help="robot/mpc/solver config (default: built-in)")
    planner.add_argument("--repeats", type=_positive_int, default=10,
                         help="timed plans per case")
    planner.add_argument("--budget", type=_positive_float, default=0.08,
                         help="wall-clock budget of the budgeted search [s]")
    planner.add_argument("--cases", nargs="+", default=["a", "b", "c", "d"],
                         choices=["a", "b", "c", "d", "e"],
                         help="a: vanilla M=120, b: M=5, c: hybrid M=5 + VF, d: VF only, "
                              "e: action policy (needs --policy) (default: a b c d)")
    planner.add_argument("--checkpoint", metavar="DIR",
                         help="value function of cases c, d (default: the shipped one)")
    planner.add_argument("--policy", metavar="DIR", help="action-policy checkpoint of case e")
    planner.add_argument("--roots", nargs="+", default=["walking", "pushed"],
                         choices=["walking", "pushed"])
    planner.add_argument("--parallel", type=_positive_int, nargs="+", default=[1],
                         help="K, parallel expansions of the vanilla case (e.g. 1 2 4 8)")
    planner.add_argument("--optimality", action="store_true",
                         help="also the exhaustive-search check for each K")
    planner.add_argument("--breakdown", action="store_true",
                         help="also: where a vanilla search step's time goes (selection, QP "
                              "build, QP solve, the rest; a step in the plan's call and in a "
                              "call of its own)")
    planner.add_argument("--set", action="append", metavar="planner.KEY=VALUE",
                         help="planner setting of every case, e.g. 'planner.rollout_buckets="
                              "[120, 480, 960]' (a short ladder of rollout solve sizes: the "
                              "fastest measured on a GPU) or planner.rollout_model=exact")
    objective = which.add_parser("objective",
                                 help="the plan against the best trot-like schedule, scored "
                                      "exactly")
    _device_argument(objective)
    objective.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    objective.add_argument("--config", metavar="YAML",
                           help="robot/mpc/solver config (default: built-in)")
    objective.add_argument("--rollouts", type=_positive_int, nargs="+", default=[120, 5],
                           help="M of the planners compared (default: 120 5)")
    objective.add_argument("--set", action="append", metavar="planner.KEY=VALUE",
                           help="planner setting, e.g. planner.timing.max_swing_legs=2")
    objective.add_argument("--log", metavar="RUN",
                           help="roots from a closed-loop run's log (mcts-gait run --out RUN) "
                                "instead of the built-in mid-trot roots")
    objective.add_argument("--every", type=_positive_int, default=1,
                           help="with --log: every K-th root")
    objective.add_argument("--limit", type=_positive_int, help="with --log: at most N roots")
    objective.add_argument("--after-push", type=float, metavar="S",
                           help="with --log: only roots planned within S seconds after a push")
    objective.add_argument("--swing-references", type=float, nargs="+", default=[0.24, 0.32],
                           metavar="S", help="reference swing times the trot-like schedules "
                                             "are also scored with (default: 0.24 0.32)")
    every = which.add_parser("all", help="every benchmark in one process (for a GPU call)")
    _device_argument(every)
    every.add_argument("--out", default=os.path.join("out", "bench"),
                       help="folder of the JSON files (default: out/bench)")
    every.add_argument("--config", metavar="YAML",
                       help="robot/mpc/solver config (default: built-in)")
    every.add_argument("--batch", type=_positive_int, nargs="+",
                       help="QP batch sizes (default: 1 120 1920 30720 122880 245760 on a GPU, "
                            "1 120 1920 7680 on a CPU)")
    every.add_argument("--repeats", type=_positive_int,
                       help="timed repeats per QP batch (default: 3 on a GPU, 5 on a CPU)")
    every.add_argument("--osqp-count", type=_positive_int,
                       help="QPs per batch also solved by OSQP (default: 50 on a GPU, 200 on a "
                            "CPU)")
    every.add_argument("--exact-count", type=_positive_int,
                       help="rollouts per batch also solved with their exact QP (default: 50 "
                            "on a GPU, 200 on a CPU)")
    every.add_argument("--planner-repeats", type=_positive_int,
                       help="timed plans per planner case and root (default: 3 on a GPU, 5 on "
                            "a CPU)")
    every.add_argument("--budget", type=_positive_float, default=0.08)
    every.add_argument("--cases", nargs="+", default=["a", "b", "c", "d"],
                       choices=["a", "b", "c", "d", "e"])
    every.add_argument("--policy", metavar="DIR", help="action-policy checkpoint of case e")
    every.add_argument("--parallel", type=_positive_int, nargs="+",
                       help="K, parallel expansions of the vanilla case (default: 4 8 on a "
                            "GPU, 1 2 4 8 on a CPU)")
    every.add_argument("--set", action="append", metavar="planner.KEY=VALUE",
                       help="planner setting of the planner cases (on a GPU after the default "
                            "'planner.rollout_buckets=[120, 480, 960]', the ladder of the "
                            "realtime-gpu config)")
    every.add_argument("--generate-robots", type=_non_negative_int, metavar="N",
                       help="robots of the MJX dataset-generation benchmark (default: 256 on a "
                            "GPU, 0 = left out, on a CPU)")
    every.add_argument("--generate-rounds", type=_positive_int, default=2,
                       help="timed planning rounds of the generation benchmark (default: 2)")
    every.add_argument("--numerics", action=argparse.BooleanOptionalAction,
                       help="also the QP solver's numerics: float32 against float64, the warm "
                            "start, on a GPU the matmul precisions (default: on; about 110 s "
                            "more on a GPU)")
    soak = which.add_parser("soak", help="long pushed runs: memory, NaN, fallbacks, falls")
    soak.add_argument("--duration", type=_positive_float, default=600.0,
                      help="simulated seconds per run (default: 600)")
    soak.add_argument("--planners", nargs="+", default=["trot", "mcts"],
                      choices=["trot", "mcts"], help="gait sources (one run each)")
    soak.add_argument("--jobs", type=_positive_int, default=2,
                      help="runs in parallel (one process each)")
    soak.add_argument("--out", default=os.path.join("runs", "soak"),
                      help="folder of the runs and soak.json (default: runs/soak)")
    soak.add_argument("--set", action="append", metavar="KEY=VALUE",
                      help="config override passed to every run")
    gen_bench = which.add_parser("generate", help="MJX dataset generation: trees/min, split")
    _generate_arguments(gen_bench, bench=True)
    gen_bench.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    gen_bench.add_argument("--batch", type=_positive_int, nargs="+", default=[2, 8, 32],
                           help="robot counts (default: 2 8 32)")
    gen_bench.add_argument("--rounds", type=_positive_int, default=3,
                           help="timed planning rounds per robot count (default: 3)")
    gen = commands.add_parser("generate", help="write a dataset of MCTS trees on MJX")
    _generate_arguments(gen, bench=False)
    gen.add_argument("--robots", type=_positive_int, default=8,
                     help="robots simulated in parallel by this process (a multiple of its "
                          "device count)")
    gen.add_argument("--trees", type=_positive_int, required=True,
                     help="stop once the dataset holds at least this many trees")
    gen.add_argument("--out", required=True, help="dataset folder (the same command continues it)")
    gen.add_argument("--seed", type=_non_negative_int, default=0, help="random seed")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    _compile_cache_argument(gen)
    gen.add_argument("--processes", type=_positive_int, default=1,
                     help="processes writing the one dataset together (jax.distributed; "
                          "start one per process with its --process-id; default: 1)")
    gen.add_argument("--process-id", type=_non_negative_int, default=0,
                     help="this process's index, 0 … --processes − 1")
    gen.add_argument("--coordinator", metavar="HOST:PORT", default="localhost:12357",
                     help="address of process 0's coordinator (default: localhost:12357)")
    train = commands.add_parser("train", help="train the value function (or the action "
                                              "policy) on tree datasets")
    train.add_argument("--data", nargs="+", required=True, help="dataset folder(s)")
    train.add_argument("--model", choices=("vf", "ap"), default="vf",
                       help="vf: the value function (node cost); ap: the action-policy "
                            "baseline (the planner's next contact) (default: vf)")
    train.add_argument("--out", required=True,
                       help="folder of the checkpoints (latest/, best/), metrics.csv, loss.png")
    train.add_argument("--epochs", type=_positive_int, help="epochs (train.epochs)")
    train.add_argument("--resume", action="store_true", help="continue from OUT/latest")
    train.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a training setting, e.g. --set batch_size=1024")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    _device_argument(train)
    show = commands.add_parser("dataset", help="print a tree dataset's summary as JSON")
    show.add_argument("folder", help="dataset folder")
    experiment = commands.add_parser("experiment", help="the paper's experiments on its "
                                                        "push protocol: CSV, JSON, PNG")
    experiment.add_argument("name", choices=("discretisation", "horizon", "replanning",
                                             "learned", "eod", "periodic"),
                            help="the figure of the paper (Figs. 3-4, 5, 6, 7, 8, 9)")
    experiment.add_argument("--quick", action="store_true",
                            help="one push at two swing phases, fewer settings, small M")
    experiment.add_argument("--out", default=os.path.join("runs", "experiments"),
                            help="folder of the runs and results (default: runs/experiments);"
                                 " finished runs in it are not run again")
    experiment.add_argument("--jobs", type=_positive_int, default=2,
                            help="runs in parallel, one process each (default: 2)")
    experiment.add_argument("--value-function", metavar="DIR",
                            help="value function of the learned planners (default: shipped)")
    experiment.add_argument("--policy", metavar="DIR",
                            help="action-policy checkpoint (adds the AP to 'learned')")
    experiment.add_argument("--ood-value-function", metavar="DIR",
                            help="a value function trained without pushes: adds 'learned''s "
                                 "out-of-distribution settings hybrid-ood and vf-ood")
    experiment.add_argument("--ood-policy", metavar="DIR",
                            help="an action policy trained without pushes (adds ap-ood)")
    experiment.add_argument("--set", action="append", metavar="KEY=VALUE",
                            help="config override passed to every run")
    experiment.add_argument("--pushes", type=_positive_int, metavar="N",
                            help="pushes per swing phase (default: the paper's 10; --quick: 1)")
    experiment.add_argument("--settings", nargs="+", metavar="LABEL",
                            help="run only these settings (e.g. mcts trot-2hz; the others' "
                                 "finished runs still enter the results): one experiment "
                                 "split over machines or devices")
    _device_argument(experiment)
    _compile_cache_argument(experiment)
    run = commands.add_parser("run", help="closed-loop walking in MuJoCo (the demo)")
    run.add_argument("--config", metavar="YAML",
                     help=f"run config: a path, or a shipped config's name "
                          f"({', '.join(shipped_configs())}; default: demo)")
    run.add_argument("--planner", choices=("mcts", "hybrid", "vf", "ap", "trot"),
                     help="gait source: vanilla MCTS, hybrid (rollouts + value function), "
                          "value function alone or the action policy (the learned ones under "
                          "the 80 ms budget), or a trot")
    run.add_argument("--checkpoint", metavar="DIR",
                     help="network checkpoint: the value function of --planner hybrid|vf "
                          "(default: the shipped one, mcts_gait/value_function) or the action "
                          "policy of --planner ap (required)")
    run.add_argument("--duration", type=float, help="simulated seconds (sim.duration)")
    run.add_argument("--out", default=os.path.join("runs", "latest"),
                     help="folder for metrics.json, figures, the log and the video "
                          "(default: runs/latest)")
    run.add_argument("--video", action="store_true", help="render an MP4 off-screen")
    run.add_argument("--viewer", action="store_true", help="open MuJoCo's interactive viewer")
    run.add_argument("--seed", type=_non_negative_int, default=0, help="planner random seed")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override one config key, e.g. --set sim.trot_frequency=2.0")
    _device_argument(run)
    _compile_cache_argument(run)
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _generate_arguments(parser: argparse.ArgumentParser, bench: bool) -> None:
    parser.add_argument("--config", metavar="YAML",
                        help="generate config: a path or a shipped config's name "
                             "(default: generate)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override one config key, e.g. --set planner.rollouts=30")
    _device_argument(parser)


# XLA's CPU backend hands matrix products, reductions and element-wise work to YNNPACK (its
# fixed cost per call made the control loop's single QP about 3x slower when these flags were
# first set). Measured interleaved on the 2-core CPU (JAX 0.10.2, 2026-12-20), against products
# only: products and reductions (the check's infinity norms over [320, B] arrays) solve 1,920
# QPs in 0.77x the time, 1,024 and 288 QPs (50 iterations) in 0.91x, plan from the pushed root
# (M = 120) in 0.91x, with M = 5 in 1.01x, and the control loop's QP in 1.04x; XLA's default
# (products fused with element-wise work as well) 0.82x at 1,920, 0.89x at 1,024, 0.93x at 288
# QPs, 0.95x for the control loop's QP; products with element-wise fusions fail on a
# [1, 192, 192] parameter's layout.
CPU_XLA_FLAGS = "--xla_cpu_experimental_ynn_fusion_type=individual_dot,reduce"

# XLA's GPU backend does the matrix products by cuBLAS instead of Triton GEMM fusions, whose
# autotuning was most of the compile time. Measured on one H200 (JAX 0.11.2, 2026-12-21), each in
# a fresh process: the vanilla K = 4 planner's two programs compiled in 31 s instead of 105 and
# 136 s (38 s with autotuning off altogether, whose plans ran 1.05-1.14x slower) and planned from
# the walking and pushed roots in 27.3 and 45.1 ms (median) against 27.1-28.2 and 43.6-45.4 ms.
GPU_XLA_FLAGS = "--xla_gpu_enable_triton_gemm=false"

# What the command line sets before JAX starts a backend, unless the process's environment has
# XLA_FLAGS of its own. XLA reads both backends' flags on either.
XLA_FLAGS = f"{CPU_XLA_FLAGS} {GPU_XLA_FLAGS}"

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def keep_freed_memory() -> bool:
    """Makes glibc's malloc keep freed memory for reuse in this process: no ``mmap`` for large
    blocks (``M_MMAP_MAX`` 0) and no trimming of the heap (``M_TRIM_THRESHOLD``).

    By default a freed block of 128 KB or more goes back to the kernel, so every call of a
    compiled XLA:CPU program (which allocates its buffers afresh) faults them in again, page by
    page: about 12,000 page faults, 40-60 ms of kernel time, in a solve of 1,920 QPs on a 2-core
    CPU, and 18,000-24,000 in a vanilla plan. With this, none. The process's memory then stays
    at its peak instead of shrinking after it. Returns whether it applied: glibc only, and not
    where the environment already sets ``MALLOC_MMAP_MAX_`` or ``MALLOC_TRIM_THRESHOLD_``
    (glibc reads those at start). The library modules do not call it; the command line does."""
    if os.environ.keys() & {"MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"}:
        return False
    import ctypes
    try:
        mallopt = ctypes.CDLL(None).mallopt      # the C library this process already runs on
    except (OSError, AttributeError):          # no mallopt there: not glibc (macOS, musl)
        return False
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def _select_device(device: str | None) -> None:
    """Must run before JAX computes anything; checks that the platform exists."""
    if device is not None:
        import jax
        jax.config.update("jax_platforms", {"cpu": "cpu", "gpu": "cuda,cpu"}[device])
        try:
            found = jax.devices()
        except Exception as err:     # JAX raises RuntimeError, or a bare AssertionError
            text = str(err).strip().splitlines()
            found, reason = [], text[0] if text else "JAX found no such backend"
        else:
            reason = f"JAX found {found[0].platform}"
        if not found or (device == "gpu" and found[0].platform != "gpu"):
            raise UsageError(f"--device {device}: no such device here ({reason})")


def default_compile_cache() -> str:
    """The compilation cache of ``run``, ``generate`` and ``experiment`` unless told otherwise:
    $JAX_COMPILATION_CACHE_DIR, else ``mcts-gait/jax`` in $XDG_CACHE_HOME (``~/.cache``)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mcts-gait", "jax")


def _use_compile_cache(choice: str | None) -> None:
    """Points JAX's persistent compilation cache at ``choice`` (a folder, 'none' for no
    cache, None for :func:`default_compile_cache`, or none with a warning where that folder
    cannot be made); before JAX compiles anything. A program compiled in more than a second is
    stored there, keyed by its HLO, the compiler options, the JAX version and the device, so a
    later process that builds the same planner loads it: the demo's 39 s of compiling become
    9 s on a 2-core CPU, and the runs of an experiment's setting after the first load theirs."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache
    path = None
    if choice != "none":
        path = os.path.abspath(os.path.expanduser(choice or default_compile_cache()))
        try:
            check_output_folder(path, "--compile-cache")
        except UsageError as err:
            if choice is not None:
                raise
            print(f"mcts-gait: no compilation cache ({err}); pass --compile-cache DIR",
                  file=sys.stderr)
            path = None
    if jax.config.jax_compilation_cache_dir != path:
        compilation_cache.reset_cache()            # a process that compiled before: re-read
        jax.config.update("jax_compilation_cache_dir", path)


def check_output_folder(path: str, option: str = "--out") -> None:
    """Raises UsageError (naming ``option``) unless ``path`` is, or can be made, a writable
    folder."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"{option} {path}: exists and is not a folder")
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".write-test-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as err:
        raise UsageError(f"{option} {path}: cannot write there ({err.strerror})") from None


def _check_run_inputs(args) -> None:
    """Everything of ``mcts-gait run`` that can be checked before compiling."""
    if args.viewer and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("--viewer needs a display (DISPLAY is not set); use --video to render "
                         "off-screen instead")
    if args.video:
        try:
            import imageio.v2  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise UsageError("--video needs imageio with ffmpeg: pip install "
                             "'mcts-gait[video]'") from None
    check_output_folder(args.out)


_EXITING = threading.Lock()


def _exit_interrupted(message: str) -> None:
    """Prints "interrupted <message>" once and ends the process with 130 (no unwinding)."""
    if _EXITING.acquire(blocking=False):
        print(f"\ninterrupted {message}", file=sys.stderr, flush=True)
        os._exit(EXIT_INTERRUPTED)
    threading.Event().wait()           # the other thread is ending the process


@contextmanager
def exit_on_interrupt(message: str):
    """While active, Ctrl-C prints ``message`` and exits with 130 at once, even inside XLA.

    Python runs signal handlers only between bytecodes, so a KeyboardInterrupt cannot stop a
    compilation; the C-level handler still writes to the wakeup file descriptor at once, and a
    thread waiting on it ends the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    previous = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    done = threading.Event()

    def watch():
        while not done.is_set():
            try:
                data = reader.recv(1)
            except OSError:
                return
            if done.is_set() or not data:
                return
            if data[0] in (signal.SIGINT, signal.SIGTERM):
                _exit_interrupted(message)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        yield
    except KeyboardInterrupt:          # raised between two XLA calls: the same exit
        _exit_interrupted(message)
    finally:
        done.set()
        signal.set_wakeup_fd(previous)
        writer.close()
        reader.close()


def _check_networks(args) -> None:
    """UsageError unless the networks ``bench planner|all`` needs are there and of their kind
    (before anything compiles)."""
    from mcts_gait import VALUE_FUNCTION
    from train.train import CheckpointError, load
    if "e" in args.cases and not args.policy:
        raise UsageError("case e (the action policy) needs --policy CHECKPOINT")
    try:
        if {"c", "d"} & set(args.cases):
            load(getattr(args, "checkpoint", None) or VALUE_FUNCTION, "vf")
        if "e" in args.cases:
            load(args.policy, "ap")
    except CheckpointError as err:
        raise UsageError(str(err)) from None


def _train(args) -> int:
    from mcts_gait import train_command
    from mpc_jax.config import from_dict, parse_overrides
    from train.dataset import DatasetError
    from train.train import CheckpointError, TrainConfig
    overrides = parse_overrides(args.set or [])
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    overrides["model"] = args.model
    try:
        config = from_dict(TrainConfig, overrides, source="--set")
    except ValueError as err:
        raise UsageError(str(err)) from None
    check_output_folder(args.out)
    with exit_on_interrupt("during train: OUT/latest holds the last finished epoch; "
                           "--resume continues"):
        try:
            return train_command.main(args, config)
        except (DatasetError, CheckpointError) as err:
            raise UsageError(str(err)) from None


def _generate(args) -> int:
    from mcts_gait import bench_generate, generate
    from sim.robot import ModelError
    from train.dataset import DatasetError
    from train.generate import load_generate_config
    try:
        config = load_generate_config(config_path(args.config, default="generate"),
                                      args.set or [])
    except (ValueError, ModelError) as err:
        raise UsageError(str(err)) from None
    if args.command == "generate":
        check_output_folder(args.out)
        import jax
        local = len(jax.local_devices())
        if args.robots % local:
            raise UsageError(f"--robots {args.robots} does not split over the {local} "
                             f"devices: use a multiple of {local}")
        with exit_on_interrupt("during generate: the dataset keeps the shards written; the "
                               "same command continues it"):
            try:
                return generate.main(args, config)
            except DatasetError as err:
                raise UsageError(str(err)) from None
    if getattr(args, "json", None):
        check_output_folder(os.path.dirname(os.path.abspath(args.json)), "--json")
    with exit_on_interrupt("during bench generate"):
        return bench_generate.main(args, config)


def main(argv: list[str] | None = None) -> int:
    if threading.current_thread() is threading.main_thread():
        # A kill (SIGTERM) ends a run as Ctrl-C does: what was simulated is written.
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:                    # argparse: --help, --version, usage errors
        return int(exit_.code or 0) if not isinstance(exit_.code, str) else EXIT_USAGE
    name = "mcts-gait " + " ".join(filter(None, [args.command, getattr(args, "benchmark", None)]))
    try:
        return _dispatch(args)
    except UsageError as err:
        print(f"{name}: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"\n{name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _start_processes(args) -> None:
    """``generate --processes N``: joins the ``jax.distributed`` run (before JAX computes)."""
    if getattr(args, "processes", 1) == 1:
        return
    if args.process_id >= args.processes:
        raise UsageError(f"--process-id {args.process_id} is not one of the {args.processes} "
                         f"processes (0 … {args.processes - 1})")
    import jax
    if args.device is not None:
        jax.config.update("jax_platforms", {"cpu": "cpu", "gpu": "cuda,cpu"}[args.device])
    try:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.processes, process_id=args.process_id)
    except Exception as err:                      # JAX raises several kinds
        raise UsageError(f"cannot join the {args.processes} processes at {args.coordinator}: "
                         f"{str(err).strip().splitlines()[0]}") from None
    # Each process computes on its own devices (JAX's default is the first global device).
    jax.config.update("jax_default_device", jax.local_devices()[0])


def _dispatch(args) -> int:
    os.environ.setdefault("XLA_FLAGS", XLA_FLAGS)            # before JAX starts a backend
    keep_freed_memory()
    _start_processes(args)
    _select_device(getattr(args, "device", None))
    if args.command in ("run", "generate", "experiment"):
        _use_compile_cache(args.compile_cache)
    from mpc_jax.config import ConfigError
    try:
        if args.command == "dataset":
            from mcts_gait import generate
            from train.dataset import DatasetError
            try:
                return generate.show(args.folder)
            except DatasetError as err:
                raise UsageError(str(err)) from None
        if args.command == "train":
            return _train(args)
        if args.command == "generate" or getattr(args, "benchmark", None) == "generate":
            return _generate(args)
        if args.command == "experiment":
            from mcts_gait import experiments
            check_output_folder(args.out)
            try:
                return experiments.main(args)
            except ValueError as err:           # an unknown --settings label
                raise UsageError(str(err)) from None
        if args.command == "run":
            from mcts_gait import run
            from sim.config import load_run_config
            from sim.robot import ModelError
            from train.train import CheckpointError
            try:
                try:
                    items = run.overrides(args)
                except ValueError as err:
                    raise UsageError(str(err)) from None
                config = load_run_config(config_path(args.config), items)
                _check_run_inputs(args)
                if args.video and not os.environ.get("DISPLAY"):
                    os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo renders
                return run.main(args, config)
            except (ConfigError, ModelError, CheckpointError) as err:
                raise UsageError(str(err)) from None
        if args.benchmark == "soak":
            from mcts_gait import bench_soak
            check_output_folder(args.out)
            return bench_soak.main(args)
        if args.config is not None:
            from mpc_jax.mpc import load_setup
            args.setup = load_setup(config_path(args.config, default="mpc"))
        else:
            args.setup = None
        if getattr(args, "json", None):
            check_output_folder(os.path.dirname(os.path.abspath(args.json)), "--json")
        if args.benchmark == "all":
            check_output_folder(args.out)
            import jax
            platform = jax.devices()[0].platform
            from mcts_gait import bench_all
            args = bench_all.with_defaults(args, platform)
            if args.generate_robots:          # the platform's default count too
                from train.generate import robot_sharding
                try:
                    robot_sharding(args.generate_robots)
                except ValueError as err:
                    raise UsageError(f"--generate-robots: {err}") from None
        if args.benchmark in ("planner", "all"):
            _check_networks(args)
        if getattr(args, "precisions", None):
            from mpc_jax.admm import MATMUL_PRECISIONS
            unknown = [p for p in args.precisions if p not in MATMUL_PRECISIONS]
            if unknown:
                raise UsageError(f"--precisions: unknown {', '.join(unknown)} (one of "
                                 f"{', '.join(MATMUL_PRECISIONS)})")
        with exit_on_interrupt(f"during bench {args.benchmark}"):
            if args.benchmark == "qp":
                from mcts_gait import bench_qp
                bench_qp.main(args)
            elif args.benchmark == "all":
                from mcts_gait import bench_all
                bench_all.main(args)
            elif args.benchmark == "objective":
                from mcts_gait import bench_objective
                from sim.log import LogError
                try:
                    bench_objective.main(args)
                except LogError as err:
                    raise UsageError(str(err)) from None
            else:
                from mcts_gait import bench_planner
                bench_planner.main(args)
        return 0
    except ConfigError as err:
        raise UsageError(str(err)) from None


if __name__ == "__main__":
    sys.exit(main())
