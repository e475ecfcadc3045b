"""Robot parameters used by the MPC and the controller.

The source of these numbers is replaceable: :class:`RobotParams` can be read from a YAML section
(``mcts_gait/configs/*.yaml``, section ``robot``) or computed from a MuJoCo model
(``sim.robot.srb_params``), which fills the same fields from the loaded MJCF. The defaults are
those computed from the shipped Aliengo MJCF at its standing pose (a test keeps them in step).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

LEGS = ("FL", "FR", "RL", "RR")
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class RobotParams:
    """Single-rigid-body and leg-geometry parameters (SI units, base frame, legs FL, FR, RL, RR).

    Attributes:
      mass: total mass m [kg].
      inertia: composite rotational inertia about the CoM in the base frame, row-major 3×3
        [kg m²].
      hip_offsets: 4 hip positions (x, y, z) relative to the CoM, base frame [m].
      foot_lateral_offset: lateral distance from the hip to the leg plane (thigh offset) [m];
        positive outward, so the nominal foot of a left leg lies at hip_y + offset.
      standing_height: nominal CoM height above the ground [m].
      gravity: gravitational acceleration [m/s²].
    """

    mass: float = 24.638
    inertia: tuple[float, ...] = (0.2461, -0.0005, -0.0150, -0.0005, 0.9691, -0.0006, -0.0150,
                                  -0.0006, 1.0032)
    hip_offsets: tuple[tuple[float, float, float], ...] = (
        (0.2407, 0.0489, 0.0129), (0.2407, -0.0531, 0.0129), (-0.2391, 0.0489, 0.0129),
        (-0.2391, -0.0531, 0.0129))
    foot_lateral_offset: float = 0.083
    standing_height: float = 0.3244
    gravity: float = GRAVITY

    def __post_init__(self):
        if not self.mass > 0:
            raise ValueError(f"robot mass must be positive, got {self.mass}")
        if len(self.inertia) != 9:
            raise ValueError(f"robot inertia must have 9 entries (row-major 3x3), "
                             f"got {len(self.inertia)}")
        inertia = np.asarray(self.inertia).reshape(3, 3)
        if not np.allclose(inertia, inertia.T) or np.linalg.eigvalsh(inertia).min() <= 0:
            raise ValueError(f"robot inertia must be symmetric positive definite, got {inertia}")
        if len(self.hip_offsets) != 4 or any(len(h) != 3 for h in self.hip_offsets):
            raise ValueError("hip_offsets must hold 4 (x, y, z) triples (FL, FR, RL, RR)")

    @property
    def inertia_matrix(self) -> jnp.ndarray:
        """[3, 3] inertia tensor."""
        return jnp.asarray(np.reshape(self.inertia, (3, 3)))

    @property
    def nominal_feet(self) -> jnp.ndarray:
        """[4, 3] nominal foot positions under each leg relative to the CoM, base frame."""
        hips = np.asarray(self.hip_offsets)
        side = np.array([1.0, -1.0, 1.0, -1.0])
        feet = hips + np.stack([np.zeros(4), side * self.foot_lateral_offset,
                                np.full(4, -self.standing_height)], axis=1)
        return jnp.asarray(feet)
