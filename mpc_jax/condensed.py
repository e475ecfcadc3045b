"""The MPC as a condensed QP over the ground reaction forces (states eliminated).

Over N steps of h = 0.04 s, with U = [u_0 … u_{N−1}] (N·12 forces) and the SRB model linearised
about the reference at every step (``mpc_jax.srb``), the states are affine in U:
X = [x_1 … x_N] = free + S U. The paper's tracking cost (Eq. 1)

    P̃ = Σ_{k=0}^{N} ‖x_k − x_ref,k‖²_Q h + Σ_{k=0}^{N−1} ‖u_k − u_ref,k‖²_R h

(the sum over u stops at N − 1: there is no u_N) is a quadratic in U. The force reference u_ref
splits the weight m·g equally between the feet in stance at that step. The QP's variables are the
force deviations ΔU = U − U_ref: P̃ = 1/2 ΔUᵀPΔU + qᵀΔU + constant with

    P = 2h (SᵀQ̄S + R̄),   q = 2h SᵀQ̄(free + S U_ref − X_ref),

so the QP's objective plus ``QP.constant`` *is* P̃ in the paper's units, without the cancellation
of two large numbers that the weight of the robot would cause in the variables U (the solver's
tolerances are then on the deviations, not on the ≈ m·g/2 forces). Constraints, per foot and
step: the outer friction pyramid |f_x|, |f_y| ≤ μ f_z and 0 ≤ f_z ≤ f_max·δ (a swing foot, δ = 0,
gets zero force) on U = U_ref + ΔU — a block-diagonal A of N·4 blocks of 5×3.

Linearisation point of step k: the reference state, the force reference u_ref,k (so the total
force is m·g whatever the schedule), and the feet positions of the schedule (feet that touch
down move to their foothold, see ``mpc_jax.footholds``); the moment of the contact forces is
taken at the reference pose (:func:`linear_model`). The states are then affine in the contact
wrench sequence (net force and moment a step) with maps that do not depend on the schedule
(:func:`wrench_prediction`, once per problem); a schedule's forces enter through its wrenches
at its feet (:func:`force_prediction`). :func:`build_qp` is exact for one schedule.
:func:`build_shared_qps` builds a batch of rollouts that share P and A (one factorisation for the
whole batch): their response to the force deviations uses the batch's mean
stance-foot positions, everything else (drift, bounds, force reference) is per rollout. Its cost
error against the exact per-rollout QPs is measured by ``mcts-gait bench qp``.

Precision. Every function here builds its products at full float32 precision (``highest``):
GPUs would otherwise use TF32 (about 1e-3 relative error per product), which the condensed
matrices (products of N step matrices) and P̃ (a quadratic form plus a constant) amplify into
percent-level cost errors.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpc_jax import srb
from mpc_jax.admm import BlockDiagonal
from mpc_jax.footholds import FootholdConfig, foot_positions
from mpc_jax.robot import RobotParams

ROWS_PER_FOOT = 5


def full_precision(fn):
    """``fn`` traced with float32 matrix products at full precision (see the module doc)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)
    return wrapper


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """MPC horizon, weights and constraints (weights per state component, SI units).

    Attributes:
      horizon: number of steps N.
      dt: step h [s].
      weight_position, weight_velocity, weight_orientation, weight_angular_rate: diagonal of
        Q_x for p_c, v_c, Φ and ω^b.
      weight_force: R_u, the same for every force component.
      friction: friction coefficient μ of the outer pyramid.
      max_normal_force: bound on f_z of a stance foot, in units of m·g.
      foothold: footholds of the feet touching down inside the horizon.
    """

    horizon: int = 16
    dt: float = 0.04
    weight_position: tuple[float, float, float] = (0.0, 0.0, 1500.0)
    weight_velocity: tuple[float, float, float] = (200.0, 200.0, 200.0)
    weight_orientation: tuple[float, float, float] = (500.0, 500.0, 0.0)
    weight_angular_rate: tuple[float, float, float] = (20.0, 20.0, 50.0)
    weight_force: float = 1e-3
    friction: float = 0.5
    max_normal_force: float = 1.0
    foothold: FootholdConfig = FootholdConfig()

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"MPC horizon must be at least 1 step, got {self.horizon}")
        if not self.dt > 0:
            raise ValueError(f"MPC dt must be positive, got {self.dt}")
        if not self.friction > 0:
            raise ValueError(f"friction coefficient must be positive, got {self.friction}")
        if not self.max_normal_force > 0:       # else a stance foot's 0 ≤ f_z ≤ bound fails
            raise ValueError(f"max_normal_force must be positive, got {self.max_normal_force}")

    @property
    def state_weights(self) -> jax.Array:
        """[12] diagonal of Q_x."""
        return jnp.asarray(self.weight_position + self.weight_velocity + self.weight_orientation
                           + self.weight_angular_rate)


class LinearModel(NamedTuple):
    """The discrete linear model along the horizon, x_{k+1} = A_k x_k + B_k v_k + c_k, in inputs
    v_k: force deviations Δu_k = u_k − ū_k from the linearisation forces (:func:`linear_model`)
    or contact wrenches (:func:`wrench_prediction`).

    Attributes:
      A: [N, 12, 12], B: [N, 12, p] (p inputs a step), c: [N, 12].
    """

    A: jax.Array
    B: jax.Array
    c: jax.Array


class Prediction(NamedTuple):
    """Condensed prediction X = free + S ΔU of the states x_1..x_N.

    Attributes:
      free: [..., N·12] states under the linearisation forces (ΔU = 0); a batch of rollouts
        sharing S has one row each.
      S: [N·12, N·p] block lower-triangular map from the inputs (force deviations: p = 12) to
        the states.
    """

    free: jax.Array
    S: jax.Array


class WrenchPrediction(NamedTuple):
    """The states x_1..x_N as an affine function of the contact wrenches, X = free + response·W.

    W = [w_0 … w_{N−1}] holds at each step the net contact force and its moment about the
    reference CoM (world frame, ``srb.contact_wrench``): the SRB dynamics are affine in it. With
    the model linearised about the reference at zero contact force (:func:`linear_model`) this
    depends on the problem's state, reference and mass properties only, not on the contact
    schedule, the feet or the forces: a planner computes it once per plan and builds every
    rollout's QP from it (:func:`build_shared_qps`).

    Attributes:
      free: [N·12] the states without contact forces.
      response: [N·12, N·6] ∂X/∂W, block lower-triangular.
    """

    free: jax.Array
    response: jax.Array


class QP(NamedTuple):
    """A condensed MPC QP in the solver's form; leading batch dimensions allowed on every field.

    The variables are ΔU = U − offset, the deviations from the force reference.

    Attributes:
      P: [n, n] (n = N·12); q: [n]; A: BlockDiagonal [N·4, 5, 3]; l, u: [m] (m = N·20).
      constant: [] so that P̃ = 1/2 ΔUᵀPΔU + qᵀΔU + constant.
      offset: [n] the force reference U_ref; forces are U = offset + ΔU.
    """

    P: jax.Array
    q: jax.Array
    A: BlockDiagonal
    l: jax.Array
    u: jax.Array
    constant: jax.Array
    offset: jax.Array

    @full_precision
    def cost(self, solution_x: jax.Array) -> jax.Array:
        """P̃ of a solution ΔU [..., n]: the objective plus the constant."""
        P_x = (jnp.einsum("ij,...j->...i", self.P, solution_x) if self.P.ndim == 2
               else jnp.einsum("...ij,...j->...i", self.P, solution_x))
        return 0.5 * jnp.sum(solution_x * P_x, -1) + jnp.sum(self.q * solution_x, -1) + \
            self.constant

    def forces(self, solution_x: jax.Array) -> jax.Array:
        """[..., N, 4, 3] ground reaction forces U = offset + ΔU."""
        return (self.offset + solution_x).reshape(solution_x.shape[:-1] + (-1, 4, 3))


def force_reference(schedule: jax.Array, body: srb.RigidBody) -> jax.Array:
    """[N, 4, 3] the weight m·g split equally between the feet in stance at each step."""
    stance = schedule.astype(body.mass.dtype)
    count = jnp.sum(stance, axis=-1, keepdims=True)
    fz = body.mass * body.gravity * stance / jnp.maximum(count, 1.0)
    zeros = jnp.zeros_like(fz)
    return jnp.stack([zeros, zeros, fz], axis=-1)


def _continuous_model(state, forces, feet, body):
    """(A, B, drift) of ẋ ≈ A x + B Δu + drift about (x̄, ū), Δu = u − ū, for one step.

    A is the state Jacobian at zero contact force: the moment of the contact forces is taken at
    the reference pose (moment arms from the reference CoM, body axes of the reference
    attitude), the convex-MPC simplification (Di Carlo et al., IROS 2018). A then depends on the
    reference only, not on the contact schedule. B and the drift f(x̄, ū) − A x̄ are exact.
    """
    A, B, _ = srb.linearize(state, jnp.zeros_like(forces), feet, body)
    drift = srb.dynamics(state, forces, feet, jnp.ones(4, state.dtype), body) - A @ state
    return A, B, drift


def linear_model(reference: jax.Array, feet: jax.Array, forces: jax.Array,
                 body: srb.RigidBody, dt: float) -> LinearModel:
    """Linearises about (reference_k, forces_k, feet_k) and discretises each step (zero-order hold).

    Args:
      reference: [N + 1, 12] reference states (the last is not used).
      feet: [N, 4, 3] feet positions per step.
      forces: [N, 4, 3] linearisation forces ū_k per step (the force reference).
      body: mass properties.
      dt: step [s].
    """
    states = reference[:feet.shape[0]]
    A, B, drift = jax.vmap(lambda x, f, r: _continuous_model(x, f, r, body))(states, forces, feet)
    A_d, integral = jax.vmap(lambda a: srb.transition(a, dt))(A)
    return LinearModel(A_d, integral @ B, jnp.einsum("kij,kj->ki", integral, drift))


@full_precision
def wrench_prediction(problem: Problem, robot: RobotParams, config: MPCConfig) -> WrenchPrediction:
    """The :class:`WrenchPrediction` of a problem over its reference's horizon N.

    Step k is linearised as :func:`linear_model` does: A_k is the state Jacobian at the
    reference state x̄_k with zero contact force, the drift is that of the rates without contact
    forces f₀, f₀(x̄_k) − A_k x̄_k, and the wrench enters through ∂ẋ/∂w at x̄_k; each step is
    discretised (zero-order hold) and the horizon condensed (:func:`condense`)."""
    body = problem.rigid_body(robot)
    states = problem.reference[:-1]
    A = jax.vmap(jax.jacfwd(lambda x: srb.free_rates(x, body)))(states)
    A_d, integral = jax.vmap(lambda a: srb.transition(a, config.dt))(A)
    unforced = (jax.vmap(lambda x: srb.free_rates(x, body))(states)
                - jnp.einsum("kij,kj->ki", A, states))                              # [N, 12]
    wrench_map = integral @ jax.vmap(lambda x: srb.wrench_rates(x, body))(states)  # [N, 12, 6]
    model = LinearModel(A_d, wrench_map, jnp.einsum("kij,kj->ki", integral, unforced))
    return WrenchPrediction(*condense(problem.state, model))


def wrench_jacobian(positions: jax.Array, feet: jax.Array) -> jax.Array:
    """[..., N, 6, 12] ∂w_k/∂u_k of the contact wrench (:func:`srb.contact_wrench`, linear in
    the forces) for forces at ``feet`` [..., N, 4, 3], about the CoM ``positions`` [N, 3]."""
    def step(position, step_feet):
        forces = jnp.zeros_like(step_feet)
        return jax.jacfwd(srb.contact_wrench, argnums=1)(position, forces, step_feet).reshape(
            6, srb.CONTROL_SIZE)
    return jnp.vectorize(step, signature="(3),(4,3)->(6,12)")(positions, feet)


def force_prediction(prediction: WrenchPrediction, wrench: jax.Array,
                     jacobian: jax.Array) -> Prediction:
    """The force-space :class:`Prediction` of the wrench-space one: X = free + S ΔU with

    free = prediction.free + response · W_ref (W_ref [..., N, 6], the wrenches of the force
    references: one free response per leading index) and S = response · blockdiag(∂w_k/∂u_k)
    (``jacobian`` [N, 6, 12] of :func:`wrench_jacobian`, one S)."""
    horizon = jacobian.shape[-3]
    blocks = prediction.response.reshape(horizon, srb.STATE_SIZE, horizon, 6)
    S = jnp.einsum("kajs,jsc->kajc", blocks, jacobian).reshape(
        horizon * srb.STATE_SIZE, horizon * srb.CONTROL_SIZE)
    free = prediction.free + wrench.reshape(wrench.shape[:-2] + (-1,)) @ prediction.response.T
    return Prediction(free, S)


def free_response(state: jax.Array, model: LinearModel) -> jax.Array:
    """[..., N·12] states x_1..x_N of the model under ΔU = 0; drifts ``model.c`` [..., N, 12]
    with leading batch dimensions give one response each (one product per step for all)."""
    def step(x, k):
        x = x @ model.A[k].T + model.c[..., k, :]
        return x, x

    start = jnp.broadcast_to(state, model.c.shape[:-2] + state.shape)
    _, states = jax.lax.scan(step, start, jnp.arange(model.A.shape[0]))     # [N, ..., 12]
    return jnp.moveaxis(states, 0, -2).reshape(model.c.shape[:-2] + (-1,))


def control_matrix(model: LinearModel) -> jax.Array:
    """[N·12, N·12] S with S[k·12:(k+1)·12, j·12:(j+1)·12] = ∂x_{k+1}/∂Δu_j."""
    horizon, nx, nu = model.B.shape

    def step(row, k):
        row = jnp.einsum("ij,njk->nik", model.A[k], row).at[k].set(model.B[k])
        return row, row

    _, rows = jax.lax.scan(step, jnp.zeros((horizon, nx, nu), model.B.dtype),
                           jnp.arange(horizon))
    return jnp.transpose(rows, (0, 2, 1, 3)).reshape(horizon * nx, horizon * nu)


def condense(state: jax.Array, model: LinearModel) -> Prediction:
    """Eliminates the states: X = free + S ΔU (one free response per drift of ``model.c``
    [..., N, 12])."""
    return Prediction(free_response(state, model), control_matrix(model))


def rollout(state: jax.Array, deviations: jax.Array, model: LinearModel) -> jax.Array:
    """[N + 1, 12] states of the linear model under force deviations ΔU [N, 12] (or [N·12])."""
    deviations = deviations.reshape(model.A.shape[0], -1)

    def step(x, k):
        x = model.A[k] @ x + model.B[k] @ deviations[k] + model.c[k]
        return x, x

    _, states = jax.lax.scan(step, state, jnp.arange(model.A.shape[0]))
    return jnp.concatenate([state[None], states])


def tracking_cost(states: jax.Array, forces: jax.Array, reference: jax.Array,
                  forces_reference: jax.Array, config: MPCConfig) -> jax.Array:
    """The paper's P̃ (Eq. 1) of a trajectory: states [N + 1, 12], forces [N, 12]."""
    q = config.state_weights.astype(states.dtype)
    state_error = states - reference
    force_error = forces.reshape(forces_reference.shape[0], -1) - forces_reference.reshape(
        forces_reference.shape[0], -1)
    return config.dt * (jnp.sum(q * state_error**2) + config.weight_force * jnp.sum(
        force_error**2))


def cost_matrix(prediction: Prediction, config: MPCConfig) -> jax.Array:
    """P = 2h (SᵀQ̄S + R̄) [n, n], the Hessian of P̃ in U."""
    S = prediction.S
    weights = jnp.tile(config.state_weights.astype(S.dtype), S.shape[0] // 12)
    hessian = S.T @ (weights[:, None] * S) + config.weight_force * jnp.eye(S.shape[1],
                                                                            dtype=S.dtype)
    return 2.0 * config.dt * hessian


def cost_vector(prediction: Prediction, state: jax.Array, reference: jax.Array,
                config: MPCConfig) -> tuple[jax.Array, jax.Array]:
    """(q [..., n], constant [...]) of P̃ = 1/2 ΔUᵀPΔU + qᵀΔU + constant, ΔU = U − U_ref, for a
    prediction linearised about the force reference U_ref (free responses [..., N·12])."""
    h = config.dt
    weights = config.state_weights.astype(state.dtype)
    q_bar = jnp.tile(weights, reference.shape[0] - 1)
    error = prediction.free - reference[1:].reshape(-1)
    q = 2.0 * h * ((q_bar * error) @ prediction.S)
    error0 = state - reference[0]
    constant = h * (jnp.sum(q_bar * error**2, axis=-1) + weights @ error0**2)
    return q, constant


def friction_constraints(schedule: jax.Array, body: srb.RigidBody,
                         config: MPCConfig) -> tuple[BlockDiagonal, jax.Array, jax.Array]:
    """Outer friction pyramid and contact-dependent normal-force bounds on the deviations ΔU.

    Per foot and step, rows [f_x − μf_z ≤ 0, f_x + μf_z ≥ 0, f_y − μf_z ≤ 0, f_y + μf_z ≥ 0,
    0 ≤ f_z ≤ δ·f_max] on f = f_ref + Δf, written as l − A f_ref ≤ A Δf ≤ u − A f_ref.

    Args:
      schedule: [..., N, 4] bool contact schedule (True = stance).

    Returns:
      (A, l, u): BlockDiagonal [N·4, 5, 3] (shared), l and u of shape [..., N·20].
    """
    horizon = schedule.shape[-2]
    dtype = body.mass.dtype
    mu = config.friction
    block = jnp.array([[1.0, 0.0, -mu], [1.0, 0.0, mu], [0.0, 1.0, -mu], [0.0, 1.0, mu],
                       [0.0, 0.0, 1.0]], dtype)
    A = BlockDiagonal(jnp.broadcast_to(block, (horizon * 4, ROWS_PER_FOOT, 3)))
    inf = jnp.inf
    lower = jnp.array([-inf, 0.0, -inf, 0.0, 0.0], dtype)
    upper_fixed = jnp.array([0.0, inf, 0.0, inf, 0.0], dtype)
    f_max = config.max_normal_force * body.mass * body.gravity
    stance = schedule.astype(dtype)[..., None]                       # [..., N, 4, 1]
    upper = upper_fixed + stance * f_max * jnp.array([0, 0, 0, 0, 1.0], dtype)
    vertical = force_reference(schedule, body)[..., 2:3]                  # [..., N, 4, 1]
    reference_rows = vertical * block[:, 2]       # A f_ref: the force reference is vertical
    batch = schedule.shape[:-2]
    lower = (lower - reference_rows).reshape(batch + (-1,))
    return A, lower, (upper - reference_rows).reshape(batch + (-1,))


class Problem(NamedTuple):
    """Everything that defines the MPC problem at one instant (a pytree of arrays).

    Attributes:
      state: [12] current SRB state.
      reference: [N + 1, 12] reference states.
      contact: [4] bool current contact state.
      feet: [4, 3] current foot positions (world).
      body: the robot's mass properties when they differ from the static ``RobotParams`` of
        the setup (a robot carrying a payload, randomised robots under ``vmap``); None: the
        setup's.
    """

    state: jax.Array
    reference: jax.Array
    contact: jax.Array
    feet: jax.Array
    body: srb.RigidBody | None = None

    def rigid_body(self, robot: RobotParams) -> srb.RigidBody:
        """The mass properties the QP uses: ``body``, or the setup's ``robot``."""
        return srb.RigidBody.from_robot(robot) if self.body is None else self.body


@full_precision
def build_qp(problem: Problem, schedule: jax.Array, robot: RobotParams,
             config: MPCConfig, ground_height: jax.Array | float = 0.0,
             prediction: WrenchPrediction | None = None) -> QP:
    """The exact condensed QP of one contact schedule [N, 4] (``prediction``: the problem's
    :func:`wrench_prediction`, computed here where None)."""
    if prediction is None:
        prediction = wrench_prediction(problem, robot, config)
    body = problem.rigid_body(robot)
    feet = foot_positions(schedule, problem.contact, problem.feet, problem.state,
                          problem.reference, robot, config.foothold, ground_height)
    forces = force_reference(schedule, body).astype(problem.state.dtype)
    positions = problem.reference[:-1, 0:3]
    predicted = force_prediction(prediction, srb.contact_wrench(positions, forces, feet),
                                 wrench_jacobian(positions, feet))
    q, constant = cost_vector(predicted, problem.state, problem.reference, config)
    A, l, u = friction_constraints(schedule, body, config)
    return QP(cost_matrix(predicted, config), q, A, l, u, constant, forces.reshape(-1))


def build_exact_qps(problem: Problem, schedules: jax.Array, robot: RobotParams,
                    config: MPCConfig, ground_height: jax.Array | float = 0.0,
                    prediction: WrenchPrediction | None = None) -> QP:
    """The exact QPs (:func:`build_qp`) of a batch of schedules [B, N, 4] from one problem.

    Returns:
      A QP with P [B, n, n], q [B, n], A shared (the friction pyramids do not depend on the
      schedule), l and u [B, m], constant [B], offset [B, n]: ``admm.solve`` solves it in
      batched mode, each QP with its own factorisation.
    """
    if prediction is None:
        prediction = wrench_prediction(problem, robot, config)
    qps = jax.vmap(lambda s: build_qp(problem, s, robot, config, ground_height,
                                      prediction))(schedules)
    return qps._replace(A=BlockDiagonal(qps.A.blocks[0]))


@full_precision
def build_shared_qps(problem: Problem, schedules: jax.Array, robot: RobotParams,
                     config: MPCConfig, ground_height: jax.Array | float = 0.0,
                     weights: jax.Array | None = None,
                     prediction: WrenchPrediction | None = None) -> QP:
    """QPs of a batch of schedules [B, N, 4] from one problem, sharing P and A.

    Each rollout's response to its own force reference is exact (its free response is that of
    its reference forces' wrenches at its own feet); the response to force deviations, S, uses
    the moment arms of the batch's mean stance-foot positions at every step (of all its feet
    where no rollout has a foot in stance). q (own free response), l and u (own contacts) and
    the constant stay per rollout. ``weights`` [B] weigh the rollouts in the shared means (0:
    the rollout does not shape the shared model). ``prediction``: the problem's
    :func:`wrench_prediction` (computed here where None).

    Returns:
      A QP with P [n, n], A shared, q [B, n], l and u [B, m], constant [B], offset [B, n].
    """
    if prediction is None:
        prediction = wrench_prediction(problem, robot, config)
    body = problem.rigid_body(robot)
    dtype = problem.state.dtype
    feet = jax.vmap(lambda s: foot_positions(s, problem.contact, problem.feet, problem.state,
                                             problem.reference, robot, config.foothold,
                                             ground_height))(schedules)      # [B, N, 4, 3]
    forces = jax.vmap(lambda s: force_reference(s, body))(schedules).astype(dtype)
    weights = (jnp.ones(feet.shape[:1], dtype) if weights is None else weights.astype(dtype))

    def total(x):             # Σ_b weight_b x_b, as a product with the weights (a GEMV)
        return jnp.tensordot(weights, x, axes=1)

    stance = (forces[..., 2:3] > 0).astype(dtype)                       # [B, N, 4, 1]
    count = total(stance)
    mean_feet = jnp.where(count > 0, total(stance * feet) / jnp.maximum(count, 1e-9),
                          total(feet) / jnp.maximum(jnp.sum(weights), 1e-9))
    positions = problem.reference[:-1, 0:3]
    predicted = force_prediction(prediction, srb.contact_wrench(positions, forces, feet),
                                 wrench_jacobian(positions, mean_feet))  # B free responses, one S
    q, constant = cost_vector(predicted, problem.state, problem.reference, config)
    A, l, u = friction_constraints(schedules, body, config)
    return QP(cost_matrix(predicted, config), q, A, l, u, constant,
              forces.reshape(forces.shape[0], -1))
