"""The MPC of the control loop: one condensed QP per tick, warm-started from the last one."""

from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import jax

from mpc_jax import admm, condensed
from mpc_jax.config import load_yaml
from mpc_jax.robot import RobotParams

# The solver settings the MPC QPs are tuned for (ρ after scaling; docs/performance-log.md holds
# the measurements behind them).
MPC_SOLVER = admm.Settings(rho=3e-5, check_termination=10, adaptive_rho_interval=10)


@dataclasses.dataclass(frozen=True)
class MPCSetup:
    """Robot, MPC and solver settings (the ``robot``, ``mpc`` and ``solver`` config sections)."""

    robot: RobotParams = RobotParams()
    mpc: condensed.MPCConfig = condensed.MPCConfig()
    solver: admm.Settings = MPC_SOLVER


def load_setup(path: str | os.PathLike) -> MPCSetup:
    """Reads an :class:`MPCSetup` from a YAML file (strict: unknown keys are errors)."""
    return load_yaml(path, MPCSetup)


class MPCResult(NamedTuple):
    """Solution of one MPC tick.

    Attributes:
      forces: [4, 3] ground reaction forces to apply now (world frame) [N].
      plan: [N, 4, 3] the planned forces over the horizon.
      cost: [] the tracking cost P̃ of the plan (paper's Eq. 1).
      solution: the QP solution (pass it back as ``warm_start`` at the next tick).
    """

    forces: jax.Array
    plan: jax.Array
    cost: jax.Array
    solution: admm.Solution


def solve_mpc(problem: condensed.Problem, schedule: jax.Array, setup: MPCSetup,
              warm_start: admm.Solution | None = None,
              ground_height: jax.Array | float = 0.0) -> MPCResult:
    """Builds and solves the MPC QP of one contact schedule [N, 4] (jittable; setup static)."""
    qp = condensed.build_qp(problem, schedule, setup.robot, setup.mpc, ground_height)
    start = None if warm_start is None else (warm_start.x, warm_start.y)
    solution = admm.solve(qp.P, qp.q, qp.A, qp.l, qp.u, warm_start=start,
                          **dataclasses.asdict(setup.solver))
    plan = qp.forces(solution.x)
    return MPCResult(plan[0], plan, qp.cost(solution.x), solution)
