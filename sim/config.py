"""The closed-loop run configuration: one YAML file, strict (see ``mpc_jax.config``).

Sections: ``model`` (MJCF path; empty: the shipped Aliengo), ``mpc``, ``solver``, ``planner``,
``controller``, ``sim`` (durations, command, pushes, gait source), ``terrain``. The robot's
single-rigid-body parameters are computed from the model, so there is no ``robot`` section.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

from mcts_jax.search import PlannerConfig
from mpc_jax import admm, condensed
from mpc_jax.config import load_yaml, parse_overrides
from mpc_jax.mpc import MPC_SOLVER
from sim.controller import ControllerConfig
from sim.terrain import TerrainConfig

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
DEMO_CONFIG = os.path.join(CONFIGS, "demo.yaml")


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Lateral pushes on the base (paper: 150 N for 100 ms every 3 s).

    Attributes:
      force: force along +y (world) [N]; 0 disables pushes.
      duration: push duration [s].
      interval: time between pushes [s]; the first comes after one interval.
      swing_phase: a push starts when the first foot to be in swing after the interval has
        covered this fraction of its swing (0 = at its liftoff).
    """

    force: float = 150.0
    duration: float = 0.1
    interval: float = 3.0
    swing_phase: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.swing_phase < 1.0:
            raise ValueError(f"swing_phase must lie in [0, 1), got {self.swing_phase}")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Attributes:
      duration: simulated time [s].
      timestep: physics step [s] (1 kHz).
      mpc_every: physics steps between MPC solves (4: 250 Hz).
      plan_every: physics steps between plans (80: 12.5 Hz).
      gait: 'mcts' or 'trot'.
      trot_frequency, trot_duty: the periodic trot [Hz], [-].
      forward, lateral, yaw_rate: the velocity command [m/s], [rad/s].
      settle_time: time standing before the command starts [s].
      fall_height: the run stops as fallen when the CoM is lower above the ground [m].
      plan_budget: the planner's wall-clock budget [s]; a longer plan counts as a timeout.
      realtime: enforce the budget (plan_with_budget; not reproducible) instead of running the
        capped search and counting timeouts.
      push: lateral pushes.
    """

    duration: float = 10.0
    timestep: float = 0.001
    mpc_every: int = 4
    plan_every: int = 80
    gait: str = "mcts"
    trot_frequency: float = 1.4
    trot_duty: float = 0.6
    forward: float = 0.3
    lateral: float = 0.0
    yaw_rate: float = 0.0
    settle_time: float = 0.5
    fall_height: float = 0.15
    plan_budget: float = 0.08
    realtime: bool = False
    push: PushConfig = PushConfig()

    def __post_init__(self):
        if self.gait not in ("mcts", "trot"):
            raise ValueError(f"sim.gait must be 'mcts' or 'trot', got {self.gait!r}")
        if self.mpc_every < 1 or self.plan_every < 1:
            raise ValueError("sim.mpc_every and sim.plan_every must be at least 1")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A closed-loop run (``mcts-gait run --config``)."""

    model: str = ""
    mpc: condensed.MPCConfig = condensed.MPCConfig()
    solver: admm.Settings = MPC_SOLVER
    planner: PlannerConfig = PlannerConfig(rollouts=5, max_expansions=40)
    controller: ControllerConfig = ControllerConfig()
    sim: SimConfig = SimConfig()
    terrain: TerrainConfig = TerrainConfig()


def load_run_config(path: str | os.PathLike | None = None,
                    overrides: Sequence[str] = ()) -> RunConfig:
    """Reads a run config (default: ``configs/demo.yaml``), with ``section.key=value``
    overrides; a relative ``model`` path is taken relative to the config file."""
    path = DEMO_CONFIG if path is None else os.fspath(path)
    config = load_yaml(path, RunConfig, parse_overrides(overrides))
    if config.model and not os.path.isabs(config.model):
        config = dataclasses.replace(config, model=os.path.join(
            os.path.dirname(os.path.abspath(path)), config.model))
    return config
