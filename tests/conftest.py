"""Runs the suite with the command line's CPU XLA flags (see ``mcts_gait.cli.CPU_XLA_FLAGS``) plus
:data:`FAST_COMPILE_XLA_FLAGS`, and one persistent JAX compilation cache, fresh for each
session, that the test modules and the commands they start in subprocesses share: a program
compiled once (the planner of one config, the generator's MJX loop) is not compiled again by a
later module or a subprocess; and the test files in the order that keeps the two workers of
``-n auto --dist loadfile`` equally busy."""

import atexit
import os
import shutil
import tempfile

from mcts_gait.cli import CPU_XLA_FLAGS

# The suite is compile-bound (most tests compile a planner, a solver or an MJX round of their own
# and run it briefly), so it asks XLA:CPU for cheaper code: its loop emitters instead of the MLIR
# fusion emitters, LLVM at -O1 (XLA's own FAST_COMPILE preset changes nothing here). On the
# 2-core CPU (2026-12-20) a physics step of the MJX loop compiled in 6.6 s instead of 16 s, the
# whole suite took 973 s instead of 1,504 s; the programs run about 1.4x slower (a solve of 1,920
# QPs: 217 ms against 154 ms) and round differently in the last bits (the tests that compare two
# programs allow for it). The command line and the library keep their flags; the benchmarks
# measure those.
FAST_COMPILE_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1"

os.environ.setdefault("XLA_FLAGS", f"{CPU_XLA_FLAGS} {FAST_COMPILE_XLA_FLAGS}")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="mcts-gait-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")


import gc  # noqa: E402

import pytest  # noqa: E402

# The files that take longest (worker seconds on a 2-core CPU, 2026-12-20), longest first. With
# ``--no-loadscope-reorder`` (pyproject.toml) xdist hands the files to its workers in collection
# order, each worker taking the next one as it runs out: longest first, the last files to start
# are short and the workers end together (xdist's own order, by test count, started the 128 s
# tour notebook, one test, last). Files not named here follow, in their usual order.
LONGEST_FIRST = ("tests/test_planner.py", "tests/test_generate.py", "tests/test_evaluators.py",
                 "tests/test_sim.py", "notebooks/tour.ipynb", "tests/test_admm.py",
                 "tests/test_experiments.py", "tests/test_train.py", "tests/test_cli.py",
                 "tests/test_condensed.py", "tests/test_admm_kernel.py", "tests/test_bench.py")


def pytest_collection_modifyitems(items):
    """Puts the files of ``LONGEST_FIRST`` first, in its order (the tests of a file keep theirs)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drops every compiled program after each test module. Each XLA:CPU executable holds
    thousands of memory mappings; a whole suite in one process would otherwise pass Linux's
    default limit of 65,530 (``vm.max_map_count``) and crash inside a compilation."""
    yield
    import jax
    jax.clear_caches()
    gc.collect()
