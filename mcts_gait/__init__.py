"""mcts-gait: non-gaited quadruped locomotion with Monte-Carlo tree search, in JAX.

The command line (``mcts-gait``) lives in :mod:`mcts_gait.cli`; the shipped YAML configs in
``mcts_gait/configs/`` (package data), found by :func:`config_path`, and the shipped value
function in ``mcts_gait/value_function/`` (:data:`VALUE_FUNCTION`).
"""

from __future__ import annotations

import os
from importlib import metadata

try:
    __version__ = metadata.version("mcts-gait")
except metadata.PackageNotFoundError:          # run from a source tree that is not installed
    __version__ = "0+unknown"

CONFIGS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")
# The shipped value function (an Orbax checkpoint of ``mcts-gait train``; README: what it saw).
VALUE_FUNCTION = os.path.join(os.path.dirname(os.path.abspath(__file__)), "value_function")


def shipped_configs() -> list[str]:
    """Names of the shipped configs (``demo``, ``mpc``, …)."""
    return sorted(f[:-5] for f in os.listdir(CONFIGS) if f.endswith(".yaml"))


def config_path(name_or_path: str | os.PathLike | None, default: str = "demo") -> str:
    """A config file's path: an existing path as given, else the shipped config of that name
    (``demo`` or ``demo.yaml``); None gives the shipped ``default``. A name that is neither is
    returned as given, so that loading it reports the missing file."""
    if name_or_path is None:
        name_or_path = default
    path = os.fspath(name_or_path)
    if os.path.exists(path) or os.sep in path:
        return path
    stem = path[:-5] if path.endswith(".yaml") else path
    shipped = os.path.join(CONFIGS, f"{stem}.yaml")
    return shipped if os.path.isfile(shipped) else path
