"""The command line: every bad input is one line on stderr and exit code 2, before anything is
compiled; Ctrl-C is exit code 130 with one line, and a run interrupted mid-simulation writes
what it simulated."""

import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import pytest

import mcts_gait
from mcts_gait import VALUE_FUNCTION, bench_planner, bench_qp, cli
from sim import loop
from sim.config import load_run_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def no_compiling(monkeypatch):
    """Fails the test if the command gets as far as compiling or benchmarking."""
    def compiled(*args, **kwargs):
        raise AssertionError("the command compiled before rejecting its input")
    monkeypatch.setattr(loop.Simulation, "warm_up", compiled)
    monkeypatch.setattr(bench_qp, "run", compiled)
    monkeypatch.setattr(bench_planner, "run", compiled)


def _binary_file(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(bytes(range(256)) * 8)
    return str(path)


def _plain_file(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("x")
    return str(path)


BAD_INPUTS = [
    # (arguments, a fragment of the one-line message); {file}/{binary} are made per test,
    # {vf} is the shipped VF
    (["run", "--duration", "0"], "must be longer than sim.settle_time"),
    (["run", "--duration", "-3"], "must be longer than sim.settle_time"),
    (["run", "--duration", "0.5"], "must be longer than sim.settle_time"),
    (["run", "--set", "planner.rollouts=0"], "planner.rollouts = 0 means scoring nodes by a "
                                             "value function"),
    (["run", "--set", "planner.tree_dt=0"], "tree_dt must be positive"),
    (["run", "--set", "planner.rollout_model=mean_feet"],
     "rollout_model must be 'shared' or 'exact'"),
    (["run", "--planner", "ap"], "--planner ap needs --checkpoint"),
    (["run", "--set", "sim.gait=policy"], "needs an action-policy checkpoint"),
    (["run", "--planner", "ap", "--checkpoint", "{vf}"],
     "holds a value function, not an action policy"),
    (["run", "--set", "sim.timestep=-0.001"], "sim.timestep must be positive"),
    (["run", "--set", "mpc.horizon=10"], "the planner's horizon (0.64 s) must equal the MPC's"),
    (["run", "--set", "mpc.dt=0.03"], "must be a multiple of the MPC step"),
    (["run", "--set", "sim.push.interval=0.05"], "push.interval (0.05 s) must be longer"),
    (["run", "--config", "{binary}"], "not a YAML text file"),
    (["run", "--config", "nowhere.yaml"], "config file not found: nowhere.yaml"),
    (["run", "--out", "{file}"], "exists and is not a folder"),
    (["run", "--out", "{file}/below"], "cannot write there"),
    (["run", "--viewer"], "--viewer needs a display"),
    (["run", "--seed", "-1"], "--seed: must be at least 0, got -1"),
    (["run", "--compile-cache", "{file}/below"],
     "--compile-cache {cwd}/a_file/below: cannot write"),
    (["run", "--set", "model=nowhere/robot.xml"], "robot model not found: {cwd}/nowhere/robot.xml"),
    (["bench", "qp", "--batch", "0"], "--batch: must be at least 1, got 0"),
    (["bench", "qp", "--repeats", "0"], "--repeats: must be at least 1"),
    (["bench", "qp", "--config", "{binary}"], "not a YAML text file"),
    (["bench", "qp", "--precisions", "BF16_X3"], "--precisions: unknown BF16_X3 (one of default"),
    (["bench", "planner", "--budget", "0"], "--budget: must be positive"),
    (["bench", "planner", "--cases", "e"], "case e (the action policy) needs --policy"),
    (["bench", "planner", "--cases", "e", "--policy", "{vf}"], "holds a value function, not"),
    (["bench", "planner", "--json", "{file}/out.json"], "--json {file}: exists and is not a"),
    (["bench", "planner", "--set", "planner.bogus=1"], "--set: unknown key 'bogus'"),
    (["bench", "all", "--set", "sim.push.force=0"], "--set: only planner.* keys apply here"),
    (["bench", "all", "--generate-robots", "-1"], "--generate-robots: must be at least 0"),
    (["bench", "soak", "--duration", "-1"], "--duration: must be positive"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
]


@pytest.mark.parametrize("argv, message", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_code_2_before_compiling(argv, message, tmp_path,
                                                                monkeypatch, capsys,
                                                                no_compiling):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    values = {"file": _plain_file(tmp_path), "binary": _binary_file(tmp_path),
              "cwd": str(tmp_path), "vf": VALUE_FUNCTION}
    argv = [a.format(**values) for a in argv]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert message.format(**values) in lines[0]
    assert lines[0].startswith("mcts-gait")


def test_video_without_the_extra_is_a_clear_error(monkeypatch, capsys, no_compiling, tmp_path):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)        # import fails
    assert cli.main(["run", "--video", "--out", str(tmp_path)]) == 2
    assert "--video needs imageio with ffmpeg" in capsys.readouterr().err


def test_gpu_on_a_machine_without_one_is_a_clear_error():
    # A fresh process: this one's JAX has chosen its platform already.
    result = subprocess.run([sys.executable, "-m", "mcts_gait.cli", "run", "--device", "gpu",
                             "--duration", "0"], capture_output=True, text=True, timeout=120)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    if "settle_time" in lines[0]:               # the device exists: the next check spoke
        pytest.skip("this machine has a GPU")
    assert "mcts-gait run: --device gpu: no such device here" in lines[0]


def test_the_command_lines_xla_flags_are_known_to_this_jax():
    """XLA aborts a process whose XLA_FLAGS name a flag it does not know, before any Python
    error; the command line sets :data:`cli.XLA_FLAGS` (CPU and GPU flags) on every platform."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    code = ("import os; from mcts_gait import cli; os.environ['XLA_FLAGS'] = cli.XLA_FLAGS; "
            "import jax.numpy as jnp; print(float((jnp.ones((3, 3)) @ jnp.ones(3)).sum()))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120, env=env)
    assert result.returncode == 0 and result.stdout.strip() == "9.0", result.stderr


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mcts-gait {mcts_gait.__version__}"


def test_shipped_configs_are_found_by_name_and_are_package_data():
    assert load_run_config("demo") == load_run_config()
    assert {"demo", "mpc", "realtime-gpu"} <= set(mcts_gait.shipped_configs())
    # The real-time GPU config is the demo with the vanilla planner of the H100 runs.
    assert load_run_config("realtime-gpu") == load_run_config("demo", overrides=[
        "planner.rollouts=120", "planner.parallel_expansions=8", "planner.max_expansions=96",
        "planner.rollout_buckets=[120, 480, 960]", "sim.realtime=true", "sim.duration=20"])
    with open(os.path.join(ROOT, "pyproject.toml")) as f:
        assert '"configs/*.yaml"' in f.read()                  # package data (and the wheel test)


def test_a_wheel_ships_the_configs(tmp_path):
    """A non-editable install finds demo.yaml: the wheel holds the configs."""
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                             "-w", str(tmp_path), ROOT],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    (wheel,) = [p for p in os.listdir(tmp_path) if p.endswith(".whl")]
    names = zipfile.ZipFile(tmp_path / wheel).namelist()
    assert "mcts_gait/configs/demo.yaml" in names and "mcts_gait/configs/mpc.yaml" in names
    assert "sim/assets/aliengo.xml" in names
    assert "mcts_gait/configs/generate.yaml" in names
    assert "mcts_gait/configs/realtime-gpu.yaml" in names
    shipped = [n[len("mcts_gait/"):] for n in names if n.startswith("mcts_gait/value_function/")]
    here = [os.path.relpath(os.path.join(root, f), os.path.join(ROOT, "mcts_gait"))
            for root, _, files in os.walk(os.path.join(ROOT, "mcts_gait", "value_function"))
            for f in files]
    assert sorted(shipped) == sorted(here) and here        # the whole Orbax checkpoint


def _start_run(tmp_path, *extra):
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-u", "-m", "mcts_gait.cli", "run", "--planner", "trot",
         "--out", str(out), "--no-progress", "--set", "sim.push.force=0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        # A shell's background job ignores SIGINT, and its children would inherit that.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return process, out


def _wait_for_line(process, fragment: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if fragment in line:
            return
        if not line and process.poll() is not None:
            raise AssertionError(f"the run ended before printing {fragment!r}: "
                                 f"{process.stderr.read()}")
    raise AssertionError(f"no {fragment!r} within {timeout} s")


def test_a_second_run_loads_every_program_from_the_compile_cache(tmp_path):
    """``--compile-cache DIR``: the first run stores its compiled programs there (all of them:
    JAX's one-second threshold is lowered to 0 here), and the same run again adds or rewrites
    no entry — it loaded every program, so nothing in them defeats the cache. ``none`` stores
    nothing, even where the environment names a cache for JAX."""
    cache, elsewhere = tmp_path / "cache", tmp_path / "elsewhere"
    env = dict(os.environ, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")

    def run(name, choice, **extra_env):
        subprocess.run([sys.executable, "-m", "mcts_gait.cli", "run", "--planner", "trot",
                        "--duration", "0.7", "--set", "sim.push.force=0", "--no-progress",
                        "--compile-cache", choice, "--out", str(tmp_path / name)],
                       env={**env, **extra_env}, check=True, capture_output=True, timeout=600)

    def entries():
        return {name: os.stat(cache / name).st_mtime_ns for name in os.listdir(cache)}

    run("first", str(cache))
    stored = entries()
    assert len(stored) > 10, stored
    run("second", str(cache))
    assert entries() == stored
    run("off", "none", JAX_COMPILATION_CACHE_DIR=str(elsewhere))
    assert not elsewhere.exists() or not os.listdir(elsewhere)


def test_the_default_compile_cache_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.default_compile_cache() == str(tmp_path / "xdg" / "mcts-gait" / "jax")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cli.default_compile_cache() == str(tmp_path / ".cache" / "mcts-gait" / "jax")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert cli.default_compile_cache() == str(tmp_path / "jax")


# Page faults of writing a fresh 64 MB block (malloc, fill, free), before and after
# keep_freed_memory, in a process of its own (mallopt lasts for the process).
_FRESH_BLOCK_FAULTS = r"""
import ctypes, resource
from mcts_gait.cli import keep_freed_memory
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]
def faults(size=64 << 20):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = libc.malloc(size)
    ctypes.memset(block, 1, size)
    libc.free(block)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
faults()
default = faults()
applied = keep_freed_memory()
faults()                                    # the heap grows once
print(applied, default, faults())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_reused_without_page_faults(monkeypatch):
    """By default glibc returns a freed 64 MB block to the kernel and the next one faults in
    page by page (16,384 pages of 4 KB); after keep_freed_memory it comes from the heap, faulted
    in already. Where the environment sets glibc's malloc variables, they are left alone."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", _FRESH_BLOCK_FAULTS], env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    applied, default, kept = out[0] == "True", int(out[1]), int(out[2])
    assert applied
    assert default > 8000, default
    assert kept < 100, kept
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert not cli.keep_freed_memory()


def test_an_unwritable_default_compile_cache_warns_and_runs_without(monkeypatch, capsys,
                                                                    tmp_path):
    import jax
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", os.path.join(_plain_file(tmp_path), "cache"))
    try:
        cli._use_compile_cache(None)
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        cli._use_compile_cache(before if before is not None else "none")
    assert jax.config.jax_compilation_cache_dir == before
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mcts-gait: no compilation cache"), lines


def test_ctrl_c_mid_simulation_writes_the_partial_run(tmp_path):
    process, out = _start_run(tmp_path, "--duration", "60")
    _wait_for_line(process, "compiled in", timeout=300)
    time.sleep(8.0)                                 # some simulated seconds (machine-dependent)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    with open(out / "metrics.json") as f:
        result = json.load(f)
    assert result["interrupted"] and 0.0 < result["duration"] < 60
    assert "INTERRUPTED" in stdout
    assert os.path.getsize(out / "gait.png") > 10_000
    assert "Traceback" not in stderr


def test_ctrl_c_while_compiling_exits_at_once_with_130(tmp_path):
    process, _ = _start_run(tmp_path, "--duration", "5")
    _wait_for_line(process, "compiling", timeout=120)
    time.sleep(1.0)                                 # inside XLA's compilation
    process.send_signal(signal.SIGINT)
    start = time.monotonic()
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert stderr.strip().splitlines()[-1] == "interrupted while compiling the controller"
    assert time.monotonic() - start < 30          # not after the compilation (a hang guard)
