"""The closed-loop run configuration: one YAML file, strict (see ``mpc_jax.config``).

Sections: ``model`` (MJCF path; empty: the shipped Aliengo), ``mpc``, ``solver``, ``planner``,
``controller``, ``sim`` (durations, command, pushes, gait source), ``terrain``. The robot's
single-rigid-body parameters are computed from the model, so there is no ``robot`` section.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

from mcts_gait import config_path
from mcts_jax.search import PlannerConfig
from mpc_jax import admm, condensed
from mpc_jax.config import load_yaml, parse_overrides
from mpc_jax.mpc import MPC_SOLVER
from sim.controller import ControllerConfig
from sim.terrain import TerrainConfig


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
        if self.duration < 0 or not self.interval > self.duration:
            raise ValueError(f"push.interval ({self.interval} s) must be longer than "
                             f"push.duration ({self.duration} s ≥ 0)")
        if not 0.0 <= self.swing_phase < 1.0:
            raise ValueError(f"swing_phase must lie in [0, 1), got {self.swing_phase}")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Attributes:
      duration: simulated time [s].
      timestep: physics step [s] (1 kHz).
      mpc_every: physics steps between MPC solves (4: 250 Hz).
      plan_every: physics steps between plans (80: 12.5 Hz).
      gait: 'mcts' (the tree search), 'policy' (the action-policy baseline, ``policy``) or
        'trot'.
      trot_frequency, trot_duty: the periodic trot [Hz], [-].
      forward, lateral, yaw_rate: the velocity command [m/s], [rad/s].
      settle_time: time standing before the command starts [s].
      fall_height: the run stops as fallen when the CoM is lower above the ground [m].
      plan_budget: the planner's wall-clock budget [s]; a longer plan counts as a timeout.
      realtime: enforce the budget (plan_with_budget; not reproducible) instead of running the
        capped search and counting timeouts.
      value_function: a value-function checkpoint (``mcts-gait train``'s ``OUT/best``) the
        planner mixes into its node costs (hybrid; with ``planner.rollouts: 0`` the VF alone);
        empty: the vanilla planner.
      policy: an action-policy checkpoint (``mcts-gait train --model ap``'s ``OUT/best``), the
        gait source of ``gait: policy``.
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
    value_function: str = ""
    policy: str = ""
    push: PushConfig = PushConfig()

    def __post_init__(self):
        if self.gait not in ("mcts", "policy", "trot"):
            raise ValueError(f"sim.gait must be 'mcts', 'policy' or 'trot', got {self.gait!r}")
        if self.gait == "policy" and not self.policy:
            raise ValueError("sim.gait 'policy' needs an action-policy checkpoint: set "
                             "sim.policy (--checkpoint)")
        if self.mpc_every < 1 or self.plan_every < 1:
            raise ValueError("sim.mpc_every and sim.plan_every must be at least 1")
        for name in ("timestep", "plan_budget", "trot_frequency"):
            if not getattr(self, name) > 0:
                raise ValueError(f"sim.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.trot_duty < 1.0:
            raise ValueError(f"sim.trot_duty must lie in (0, 1), got {self.trot_duty}")
        if self.settle_time < 0 or self.fall_height < 0:
            raise ValueError("sim.settle_time and sim.fall_height must be non-negative")
        if not self.duration > self.settle_time:
            raise ValueError(f"sim.duration ({self.duration} s) must be longer than "
                             f"sim.settle_time ({self.settle_time} s, standing before walking)")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A closed-loop run (``mcts-gait run --config``); the sections must agree: the planner's
    horizon is the MPC's and its tree step a multiple of the MPC's step, and the MCTS gait source
    needs rollouts (M = 0 scores nodes by a value function alone, which a run has not got)."""

    model: str = ""
    mpc: condensed.MPCConfig = condensed.MPCConfig()
    solver: admm.Settings = MPC_SOLVER
    planner: PlannerConfig = PlannerConfig(rollouts=5, max_expansions=40)
    controller: ControllerConfig = ControllerConfig()
    sim: SimConfig = SimConfig()
    terrain: TerrainConfig = TerrainConfig()

    def __post_init__(self):
        if self.sim.gait == "trot":
            return
        self.planner.check_mpc(self.mpc)
        if self.sim.gait == "mcts" and self.planner.rollouts == 0 and not self.sim.value_function:
            raise ValueError("planner.rollouts = 0 means scoring nodes by a value function "
                             "alone, and the run has none: use planner.rollouts ≥ 1 or set "
                             "sim.value_function (--checkpoint)")
        if (self.sim.plan_every * self.sim.timestep) > self.planner.horizon + 1e-9:
            raise ValueError(f"plans every {self.sim.plan_every * self.sim.timestep:g} s "
                             f"outlast the planner's horizon ({self.planner.horizon:g} s)")


def load_run_config(path: str | os.PathLike | None = None,
                    overrides: Sequence[str] = ()) -> RunConfig:
    """Reads a run config (default: the shipped ``demo.yaml``; a bare name such as ``demo``
    names a shipped config), with ``section.key=value`` overrides (see :func:`load_config`)."""
    return load_config(config_path(path), RunConfig, overrides)


def load_config(path: str | os.PathLike, schema: type, overrides: Sequence[str] = ()):
    """A config file with a ``model`` key into ``schema``, with overrides. A relative ``model``
    path is taken relative to the config file, or to the current directory when an override
    sets it."""
    parsed = parse_overrides(overrides)
    config = load_yaml(path, schema, parsed)
    if config.model and not os.path.isabs(config.model):
        base = os.getcwd() if "model" in parsed else os.path.dirname(os.path.abspath(path))
        config = dataclasses.replace(config, model=os.path.join(base, config.model))
    return config
