"""Single-rigid-body (SRB) model of the robot (the paper's Eq. 2), its linearisation and
discretisation.

State x = [p_c (3), v_c (3), Φ = (roll, pitch, yaw) (3), ω^b (3)] (12): CoM position and velocity
in the world frame, ZYX Euler angles of the base, angular velocity in the base frame. Control
u = [f_FL, f_FR, f_RL, f_RR] (12): ground reaction forces in the world frame. Feet positions are
world-frame points; r_i = p_foot,i − p_c.

    ṗ_c = v_c
    v̇_c = 1/m Σ δ_i f_i + g
    Φ̇   = E'⁻¹(Φ) ω^b
    ω̇^b = I⁻¹ ( Rᵀ(Φ) Σ δ_i r_i × f_i − ω^b × I ω^b )

The paper writes the moment as I⁻¹ r_i × f_i with r_i, f_i in the world frame; the torque is
rotated into the base frame here (Rᵀ), where I and ω^b live, as in its MPC reference (Turrisi et
al. 2024). The gyroscopic term is included.

Discretisation (:func:`discretize`) is the exact zero-order hold of the linearised system over one
MPC step h: A_d = e^{Ah}, [B_d, c_d] = (∫₀ʰ e^{Aτ} dτ) [B, c], from one matrix exponential.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpc_jax.robot import RobotParams

STATE_SIZE = 12
CONTROL_SIZE = 12
MAX_SQUARINGS = 8      # of the matrix exponential (see transition)


class RigidBody(NamedTuple):
    """Mass properties as arrays (a pytree, so robots can be batched with ``vmap``).

    Attributes:
      mass: [] total mass [kg].
      inertia: [3, 3] inertia about the CoM, base frame [kg m²].
      gravity: [] gravitational acceleration [m/s²] (acting along −z).
    """

    mass: jax.Array
    inertia: jax.Array
    gravity: jax.Array

    @classmethod
    def from_robot(cls, robot: RobotParams) -> RigidBody:
        return cls(jnp.asarray(robot.mass), robot.inertia_matrix, jnp.asarray(robot.gravity))


def rotation_matrix(euler: jax.Array) -> jax.Array:
    """[3] (roll, pitch, yaw) → [3, 3] base-to-world rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    roll, pitch, yaw = euler[0], euler[1], euler[2]
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def euler_rate_matrix(euler: jax.Array) -> jax.Array:
    """E'⁻¹(Φ): [3] Euler angles → [3, 3] map from base-frame angular velocity to ZYX Euler rates.

    Singular at pitch = ±π/2 (never reached by a walking robot).
    """
    roll, pitch = euler[0], euler[1]
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    cp, tp = jnp.cos(pitch), jnp.tan(pitch)
    return jnp.array([
        [1.0, sr * tp, cr * tp],
        [0.0, cr, -sr],
        [0.0, sr / cp, cr / cp],
    ])


def contact_wrench(position: jax.Array, forces: jax.Array, feet: jax.Array) -> jax.Array:
    """[..., 6] the net contact force Σ f_i and its moment about the CoM Σ (p_i − p_c) × f_i,
    world frame, of forces [..., 4, 3] at feet [..., 4, 3] (``position`` [..., 3] broadcasts
    over the leading dimensions).

    Written component by component, the sums over the four legs as additions: under a batch
    of rollouts, XLA:CPU runs ``jnp.cross`` (a concatenation) and sums over an axis of four
    (reductions) several times slower than element-wise work.
    """
    r = feet - position[..., None, :]

    def legs(x):                                              # [..., 4] → [...]
        return x[..., 0] + x[..., 1] + x[..., 2] + x[..., 3]

    (rx, ry, rz), (fx, fy, fz) = (jnp.moveaxis(r, -1, 0), jnp.moveaxis(forces, -1, 0))
    return jnp.stack([legs(fx), legs(fy), legs(fz), legs(ry * fz - rz * fy),
                      legs(rz * fx - rx * fz), legs(rx * fy - ry * fx)], axis=-1)


def free_rates(state: jax.Array, body: RigidBody) -> jax.Array:
    """[12] ẋ without contact forces: ṗ_c = v_c, v̇_c = g, Φ̇ = E'⁻¹ω^b, ω̇^b = −I⁻¹(ω^b × Iω^b)."""
    velocity, euler, omega = state[3:6], state[6:9], state[9:12]
    inertia = body.inertia.astype(state.dtype)
    gravity = jnp.array([0.0, 0.0, -1.0], state.dtype) * body.gravity
    return jnp.concatenate([velocity, gravity, euler_rate_matrix(euler) @ omega,
                            -jnp.linalg.solve(inertia, jnp.cross(omega, inertia @ omega))])


def wrench_rates(state: jax.Array, body: RigidBody) -> jax.Array:
    """[12, 6] ∂ẋ/∂w of the contact wrench w (:func:`contact_wrench`): v̇_c += F/m,
    ω̇^b += I⁻¹ Rᵀ(Φ) τ."""
    dtype = state.dtype
    inertia = body.inertia.astype(dtype)
    rates = jnp.zeros((STATE_SIZE, 6), dtype).at[3:6, 0:3].set(jnp.eye(3, dtype=dtype)
                                                               / body.mass)
    return rates.at[9:12, 3:6].set(jnp.linalg.solve(inertia, rotation_matrix(state[6:9]).T))


def dynamics(state: jax.Array, forces: jax.Array, feet: jax.Array, contact: jax.Array,
             body: RigidBody) -> jax.Array:
    """The continuous SRB dynamics ẋ = f(x, u) of Eq. 2, affine in the contact wrench:
    f = :func:`free_rates` + :func:`wrench_rates` · :func:`contact_wrench`.

    Args:
      state: [12] x.
      forces: [4, 3] or [12] ground reaction forces, world frame [N].
      feet: [4, 3] foot positions, world frame [m].
      contact: [4] contact flags δ (bool or 0/1); forces of feet not in contact are ignored.
      body: mass properties.

    Returns:
      [12] ẋ.
    """
    forces = forces.reshape(4, 3) * jnp.asarray(contact, state.dtype)[:, None]
    return (free_rates(state, body)
            + wrench_rates(state, body) @ contact_wrench(state[0:3], forces, feet))


def linearize(state: jax.Array, forces: jax.Array, feet: jax.Array,
              body: RigidBody) -> tuple[jax.Array, jax.Array, jax.Array]:
    """First-order Taylor expansion of the dynamics about (x̄, ū) with all feet in contact.

    Contact gating is left to the QP's force bounds (a swing foot's force is constrained to zero),
    so one model serves every contact schedule.

    Args:
      state: [12] linearisation state x̄.
      forces: [4, 3] or [12] linearisation forces ū.
      feet: [4, 3] foot positions.
      body: mass properties.

    Returns:
      (A [12, 12], B [12, 12], c [12]) with f(x, u) ≈ A x + B u + c near (x̄, ū).
    """
    forces = forces.reshape(-1)
    contact = jnp.ones(4, state.dtype)

    def f(x, u):
        return dynamics(x, u, feet, contact, body)

    A, B = jax.jacfwd(f, argnums=(0, 1))(state, forces)
    c = f(state, forces) - A @ state - B @ forces
    return A, B, c


def discretize(A: jax.Array, B: jax.Array, c: jax.Array,
               dt: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Zero-order-hold discretisation of ẋ = Ax + Bu + c over a step ``dt`` [s].

    Returns (A_d, B_d, c_d) with x_{k+1} = A_d x_k + B_d u_k + c_d.
    """
    A_d, integral = transition(A, dt)
    return A_d, integral @ B, integral @ c


def transition(A: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """(e^{A dt}, ∫₀^dt e^{Aτ} dτ) for a [n, n] matrix A, from one 2n×2n matrix exponential.

    The exponential is a Taylor polynomial of M / 2^s (‖M / 2^s‖₁ ≤ 1/2; order 8 in float32,
    14 in float64, so the truncation is below the precision) squared s times, with s ≤
    ``MAX_SQUARINGS`` chosen from the norm; the squarings are a static sequence of selected
    products, so the program has no loop or branch (``jax.scipy.linalg.expm`` evaluates
    several Padé orders and runs three loops, each a device round trip per trip on a GPU).
    Its error is that of ``expm`` (tested against SciPy's) for ‖M‖₁ up to 2^(MAX_SQUARINGS − 1)
    = 128, far beyond an SRB model's (‖A dt‖₁ is about dt); above, the result is NaN (a QP built
    from it is reported non-finite), not a silently wrong model."""
    n = A.shape[-1]
    top = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)], axis=-1)
    M = jnp.concatenate([top, jnp.zeros((n, 2 * n), A.dtype)], axis=-2) * dt
    norm = jnp.max(jnp.sum(jnp.abs(M), axis=-2))
    squarings = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-30) / 0.5)), 0, MAX_SQUARINGS)
    X = M / 2.0 ** squarings
    order = 14 if A.dtype == jnp.float64 else 8
    eye = jnp.eye(2 * n, dtype=A.dtype)
    exp = eye + X / order
    for k in range(order - 1, 0, -1):                                  # Horner
        exp = eye + (X @ exp) / k
    for i in range(MAX_SQUARINGS):
        exp = jnp.where(i < squarings, exp @ exp, exp)
    exp = jnp.where(norm <= 2.0 ** (MAX_SQUARINGS - 1), exp, jnp.nan)
    return exp[:n, :n], exp[:n, n:]
