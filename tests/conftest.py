"""Runs the suite with the command line's CPU XLA flags (see ``mcts_gait.cli.CPU_XLA_FLAGS``) and
one persistent JAX compilation cache, fresh for each session, that the test modules and the
commands they start in subprocesses share: a program compiled once (the planner of one config,
the generator's MJX loop) is not compiled again by a later module or a subprocess."""

import atexit
import os
import shutil
import tempfile

from mcts_gait.cli import CPU_XLA_FLAGS

os.environ.setdefault("XLA_FLAGS", CPU_XLA_FLAGS)
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="mcts-gait-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drops every compiled program after each test module. Each XLA:CPU executable holds
    thousands of memory mappings; a whole suite in one process would otherwise pass Linux's
    default limit of 65,530 (``vm.max_map_count``) and crash inside a compilation."""
    yield
    import jax
    jax.clear_caches()
    gc.collect()
