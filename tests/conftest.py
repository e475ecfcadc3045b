"""Runs the suite with the command line's CPU XLA flags (see ``mcts_gait.cli.CPU_XLA_FLAGS``)."""

import os

from mcts_gait.cli import CPU_XLA_FLAGS

os.environ.setdefault("XLA_FLAGS", CPU_XLA_FLAGS)
