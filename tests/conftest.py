"""Runs the suite with the command line's CPU XLA flags (see ``mcts_gait.cli.CPU_XLA_FLAGS``)."""

import os

from mcts_gait.cli import CPU_XLA_FLAGS

os.environ.setdefault("XLA_FLAGS", CPU_XLA_FLAGS)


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
