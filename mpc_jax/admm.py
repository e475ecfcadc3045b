"""A batched, jitted ADMM solver for convex quadratic programs (OSQP's algorithm, dense, in JAX).

Solves, for every problem of a batch,

    minimise   1/2 xᵀ P x + qᵀ x        subject to   l ≤ A x ≤ u,

with x ∈ Rⁿ, A ∈ R^{m×n}; entries of l and u may be ±inf. The algorithm is OSQP's (Stellato et al.,
"OSQP: an operator splitting solver for quadratic programs", 2020): Ruiz equilibration and cost
scaling, over-relaxation α, a per-row ρ (1e3·ρ on equality rows, 1e-6 on free rows), adaptive ρ,
termination on the unscaled primal and dual residuals with eps_abs/eps_rel, and detection of primal
and dual infeasibility from the iterate differences. Linear systems are solved with a precomputed
inverse of the reduced KKT matrix P + σI + Aᵀdiag(ρ)A, so an iteration is a matrix product.

Batching. Leading dimensions of the inputs are batch dimensions and broadcast against each other.
- *Shared* mode (P and A have no batch dimensions): the batch shares one KKT inverse, so every
  iteration of the whole batch is one matrix-matrix product. The scaling, ρ and its adaptation are
  then common to the batch (ρ adapts to the geometric mean of the batch's residual ratios, and a
  row counts as an equality or a free row only where it is one in every problem). Each problem
  still stops on its own tolerances and reports its own status; a converged problem is frozen.
- *Batched* mode (P or A batched): everything is per problem, and the result of each problem is
  the one it gets when solved alone.

Constraint matrices can be dense arrays or :class:`BlockDiagonal` (identical results, far fewer
operations for block-structured constraints such as friction pyramids).

Statuses are integers (:class:`Status`); an infeasible or unbounded problem, one with NaN/inf in
P, q or A (or NaN in l, u), or a non-convex one (P not positive semidefinite, detected as OSQP
does: the factorisation of the KKT matrix fails, at the start or after a ρ update) returns its
status and finite arrays, never NaN. A warm start with non-finite entries is ignored for that
problem (it starts cold).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpc_jax import admm_kernel

# Numerical constants of OSQP (osqp/include/constants.h).
RHO_MIN = 1e-6
RHO_MAX = 1e6
RHO_EQ_OVER_RHO_INEQ = 1e3
RHO_TOL = 1e-4            # rows with u - l below this (scaled) are equalities
INFINITY = 1e20           # bounds at or beyond this magnitude are infinite
MIN_SCALING = 1e-4
MAX_SCALING = 1e4
DIVISION_TOL = 1e-30
MIN_TAIL = 8              # a tail of fewer problems is not split off again (launch-bound)
# A level of at least this many problems is bandwidth-bound on a GPU (below it an iteration costs
# about the same whatever the size): its tail is Settings.large_tail_fraction, and
# iteration_kernel='auto' runs the kernels of admm_kernel there.
LARGE_BATCH = 16384
# Values of Settings.matmul_precision: JAX's precision levels and its dot-algorithm presets.
MATMUL_PRECISIONS = ("default", "high", "highest",
                     *(p.name for p in jax.lax.DotAlgorithmPreset if p.name != "DEFAULT"))
ITERATION_KERNELS = ("auto", "xla", "pallas")


class Status:
    """Exit status codes of :func:`solve` (``Solution.status``)."""

    SOLVED = 0
    MAX_ITER_REACHED = 1
    PRIMAL_INFEASIBLE = 2
    DUAL_INFEASIBLE = 3
    NON_FINITE_INPUT = 4
    NON_CONVEX = 5          # the KKT matrix P + σI + Aᵀdiag(ρ)A is not positive definite
    NAMES = ("solved", "max_iter_reached", "primal_infeasible", "dual_infeasible",
             "non_finite_input", "non_convex")


def status_name(status) -> str | np.ndarray:
    """The name of a status code, or an array of names for an array of codes."""
    codes = np.asarray(status)
    names = np.asarray(Status.NAMES)[codes]
    return str(names) if names.ndim == 0 else names


@dataclasses.dataclass(frozen=True)
class Settings:
    """Solver settings (OSQP's names and defaults, except check_termination and the rho interval).

    Attributes:
      eps_abs, eps_rel: absolute and relative tolerances of the primal and dual residuals.
      eps_prim_inf, eps_dual_inf: tolerances of the infeasibility certificates.
      detect_infeasibility: test OSQP's primal and dual infeasibility certificates at each
        check (statuses PRIMAL_INFEASIBLE, DUAL_INFEASIBLE). Off, a check skips them, about a
        third of its work on a CPU (batch 1,920: 2.9 instead of 4.6 ms), and an infeasible
        problem runs to max_iter (MAX_ITER_REACHED). Only for QPs that are feasible and bounded
        by construction, as the planner's rollouts are (``condensed``: f = 0 meets every
        constraint, and the force bounds enclose a bounded set).
      max_iter: iteration limit.
      rho: initial ADMM step size ρ (of the scaled problem). OSQP's 0.1 is the default; the
        condensed SRB-MPC QPs converge in the fewest iterations from 3e-5 with checks and ρ
        updates every 10 iterations (``mpc_jax.mpc.MPC_SOLVER``, the MPC's settings).
      sigma: regularisation σ of the x-update.
      alpha: over-relaxation α in (0, 2).
      adaptive_rho: adapt ρ to balance the residuals.
      adaptive_rho_interval: iterations between ρ updates (a multiple of check_termination).
      adaptive_rho_tolerance: ρ changes only if the estimate differs by more than this factor.
      check_termination: iterations between residual checks.
      scaling: Ruiz equilibration iterations (0 switches scaling off).
      tail_fraction: once at most this fraction of a batch still runs, those problems carry on
        as a batch of their own, and so on while a tail holds at least ``MIN_TAIL`` problems
        (0 switches this off; the results do not depend on it beyond the shared ρ adaptation,
        which then follows the remaining problems). The default suits the planner's rollout
        solves (a few thousand QPs, which stop after 50 iterations).
      large_tail_fraction: the tail_fraction of a level of at least ``LARGE_BATCH`` problems.
        There an iteration's cost grows with the batch, and halves pay although each level
        compiles once more (H200, 122,880 QPs: +16–21 % QP/s over 0.125).
      unroll: unroll the iterations between checks (fewer loop launches on a GPU).
      matmul_precision: precision of the matrix products: 'highest' (full float32), 'default'
        (on a GPU, TF32 tensor cores: about 1e-3 relative error per product), 'high', or the
        name of a ``jax.lax.DotAlgorithmPreset`` that the device supports, e.g. on a GPU
        'BF16_BF16_F32_X3' (three bfloat16 tensor-core passes, about 1e-5), 'BF16_BF16_F32_X6'
        or 'TF32_TF32_F32_X3' (about float32's accuracy, on tensor cores).
      iteration_kernel: how a chunk runs: 'xla' (one XLA operation after another), 'pallas'
        (an iteration is the KKT product, then one kernel for the rest,
        :func:`admm_kernel.step`, and the check's norms are one kernel,
        :func:`admm_kernel.norms`: a ``BlockDiagonal`` A, float32; on a device other than a
        GPU they run in Pallas's interpreter, for tests) or 'auto' (the default: 'pallas' on
        a GPU for a level of at least ``LARGE_BATCH`` problems with a ``BlockDiagonal`` A,
        else 'xla'). On an H200 at 245,760 QPs the kernels make a solve 1.27× faster; at a
        few thousand QPs a chunk is launch-bound and they do not pay.
    """

    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    eps_prim_inf: float = 1e-4
    eps_dual_inf: float = 1e-4
    detect_infeasibility: bool = True
    max_iter: int = 4000
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25
    adaptive_rho_tolerance: float = 5.0
    check_termination: int = 5
    scaling: int = 10
    tail_fraction: float = 0.125
    large_tail_fraction: float = 0.5
    unroll: bool = False
    matmul_precision: str = "highest"
    iteration_kernel: str = "auto"

    def __post_init__(self):
        if not 0.0 < self.alpha < 2.0:
            raise ValueError(f"alpha must lie in (0, 2), got {self.alpha}")
        for name in ("eps_abs", "eps_rel", "eps_prim_inf", "eps_dual_inf", "rho", "sigma",
                     "adaptive_rho_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("max_iter", "check_termination", "adaptive_rho_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.adaptive_rho_interval % self.check_termination:
            raise ValueError("adaptive_rho_interval must be a multiple of check_termination, got "
                             f"{self.adaptive_rho_interval} and {self.check_termination}")
        if self.scaling < 0:
            raise ValueError(f"scaling must be non-negative, got {self.scaling}")
        for name in ("tail_fraction", "large_tail_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {getattr(self, name)}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError("matmul_precision must be 'default', 'high', 'highest' or a "
                             "jax.lax.DotAlgorithmPreset name (e.g. 'BF16_BF16_F32_X3'), got "
                             f"{self.matmul_precision!r}")
        if self.iteration_kernel not in ITERATION_KERNELS:
            raise ValueError(f"iteration_kernel must be one of {', '.join(ITERATION_KERNELS)}, "
                             f"got {self.iteration_kernel!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BlockDiagonal:
    """A block-diagonal constraint matrix A = blockdiag(blocks[0], …, blocks[K-1]).

    Attributes:
      blocks: [..., K, r, c] the diagonal blocks; A has shape [..., K·r, K·c].
    """

    blocks: jax.Array

    @property
    def shape(self) -> tuple[int, ...]:
        *batch, k, r, c = self.blocks.shape
        return (*batch, k * r, k * c)

    def todense(self) -> jax.Array:
        """The dense [..., K·r, K·c] matrix; numpy blocks give a numpy matrix of their dtype
        (float64 for the reference solvers, which JAX would round to float32)."""
        *batch, k, r, c = self.blocks.shape
        xp = np if isinstance(self.blocks, np.ndarray) else jnp
        eye = xp.eye(k, dtype=self.blocks.dtype)
        dense = xp.einsum("...kab,kl->...kalb", self.blocks, eye)
        return dense.reshape(*batch, k * r, k * c)

    @classmethod
    def from_dense(cls, A, count: int) -> BlockDiagonal:
        """The ``count`` equal diagonal blocks of a dense [..., m, n] matrix (entries off the
        blocks are dropped: check them with :func:`block_count`)."""
        A = jnp.asarray(A)
        *batch, m, n = A.shape
        r, c = m // count, n // count
        grid = A.reshape(*batch, count, r, count, c)
        index = jnp.arange(count)
        return cls(jnp.moveaxis(grid[..., index, :, index, :], 0, -3))


def block_count(A) -> int:
    """The largest K such that the concrete dense matrix A [..., m, n] (every batch entry) is
    block-diagonal with K equal blocks of [m/K, n/K] (1: no such structure). Host-side numpy."""
    support = np.any(np.asarray(A) != 0, axis=tuple(range(np.ndim(A) - 2)))
    m, n = support.shape
    for k in range(min(m, n), 1, -1):
        if m % k or n % k:
            continue
        rows, cols = np.arange(m) // (m // k), np.arange(n) // (n // k)
        if not support[rows[:, None] != cols[None, :]].any():
            return k
    return 1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`; every field has the batch shape of the inputs in front.

    Attributes:
      x: [..., n] primal solution.
      y: [..., m] dual solution (multipliers of l ≤ Ax ≤ u).
      z: [..., m] the projection of Ax onto [l, u].
      status: [...] int32 :class:`Status` code.
      iterations: [...] int32 ADMM iterations run.
      objective: [...] 1/2 xᵀPx + qᵀx at x.
      prim_res: [...] ‖Ax − z‖∞ at x (0 for a problem stopped before its first check: invalid
        input, crossed bounds, a P found non-convex at the start).
      dual_res: [...] ‖Px + q + Aᵀy‖∞ at x (likewise).
    """

    x: jax.Array
    y: jax.Array
    z: jax.Array
    status: jax.Array
    iterations: jax.Array
    objective: jax.Array
    prim_res: jax.Array
    dual_res: jax.Array


def solve(P, q, A, l, u, *, eps_abs: float = 1e-3, eps_rel: float = 1e-3,
          eps_prim_inf: float = 1e-4, eps_dual_inf: float = 1e-4,
          detect_infeasibility: bool = True, max_iter: int = 4000,
          rho: float = 0.1, sigma: float = 1e-6, alpha: float = 1.6, adaptive_rho: bool = True,
          adaptive_rho_interval: int = 25, adaptive_rho_tolerance: float = 5.0,
          check_termination: int = 5, scaling: int = 10, tail_fraction: float = 0.125,
          large_tail_fraction: float = 0.5, unroll: bool = False,
          matmul_precision: str = "highest", iteration_kernel: str = "auto",
          warm_start: tuple | None = None) -> Solution:
    """Solves min 1/2 xᵀPx + qᵀx s.t. l ≤ Ax ≤ u for a batch of QPs (see the module docstring).

    Args:
      P: [..., n, n] symmetric positive semidefinite cost matrix.
      q: [..., n] linear cost.
      A: [..., m, n] constraint matrix, or a :class:`BlockDiagonal`. A numpy A (host data:
        no device copy is made to look at it) is searched for equal diagonal blocks
        (:func:`block_count`) and solved as a ``BlockDiagonal`` if it has them; for a JAX array
        or under ``jit`` pass ``BlockDiagonal(blocks)`` (or ``BlockDiagonal.from_dense(A, K)``)
        to get the block-sparse products.
      l, u: [..., m] bounds (may hold -inf / +inf).
      warm_start: optional ``(x, y)`` of shapes broadcastable to [..., n] and [..., m]; ``y`` may
        be None. Typically the previous solution of a similar problem. A problem whose warm
        start holds NaN or inf starts cold instead.
      The remaining keywords are :class:`Settings`.

    Returns:
      A :class:`Solution`. numpy and JAX arrays are accepted; the dtype follows the inputs (float64
      needs ``jax_enable_x64``). ``solve`` is pure and can be used inside ``jit`` and ``vmap``.
    """
    settings = Settings(eps_abs=eps_abs, eps_rel=eps_rel, eps_prim_inf=eps_prim_inf,
                        eps_dual_inf=eps_dual_inf, detect_infeasibility=detect_infeasibility,
                        max_iter=max_iter, rho=rho, sigma=sigma,
                        alpha=alpha, adaptive_rho=adaptive_rho,
                        adaptive_rho_interval=adaptive_rho_interval,
                        adaptive_rho_tolerance=adaptive_rho_tolerance,
                        check_termination=check_termination, scaling=scaling,
                        tail_fraction=tail_fraction,
                        large_tail_fraction=large_tail_fraction, unroll=unroll,
                        matmul_precision=matmul_precision, iteration_kernel=iteration_kernel)
    P, q, A, l, u, x0, y0, batch_shape = _canonicalise(P, q, A, l, u, warm_start)
    solution = _solve(P, q, A, l, u, x0, y0, settings=settings)
    return jax.tree.map(lambda a: a.reshape(batch_shape + a.shape[1:]), solution)


# ---------------------------------------------------------------------------------------------
# Internal layout: the batch is the *last* axis of every vector (x is [n, B], v is [m, B]) and of
# the blocks of a BlockDiagonal A ([K, r, c, B']), which keeps the per-row work contiguous along
# the batch, and the *first* axis of the dense matrices (P, a dense A and the KKT inverse are
# [B', p, q]), the layout of a batched matrix-vector product (batch-last matrices made the CPU's
# batched products 18× slower). Shared data carry a batch axis of size 1 (B' = 1: P is [1, n, n]
# shared or [B, n, n] batched), so one code path serves both modes.


def _canonicalise(P, q, A, l, u, warm_start):
    """Checks shapes; returns batch-last arrays and the batch shape of the inputs."""
    if isinstance(A, np.ndarray) and A.ndim >= 2 and (count := block_count(A)) > 1:
        A = BlockDiagonal.from_dense(A, count)        # a host (numpy) A with block structure
    blocked = isinstance(A, BlockDiagonal)
    arrays = [P, q, A.blocks if blocked else A, l, u]
    for name, a in zip("PqAlu", arrays, strict=True):
        if a is None:
            raise ValueError(f"{name} must be an array, got None (use zeros for no linear cost, "
                             "±inf for a free bound)")
    dtype = jnp.result_type(*[jnp.asarray(a).dtype for a in arrays])
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    P, q, a_data, l, u = (jnp.asarray(a, dtype) for a in arrays)
    if blocked and a_data.ndim < 3:
        raise ValueError(f"BlockDiagonal blocks must have shape [..., K, r, c], got {a_data.shape}")
    if P.ndim < 2 or P.shape[-1] != P.shape[-2]:
        raise ValueError(f"P must have shape [..., n, n], got {P.shape}")
    n = P.shape[-1]
    a_shape = BlockDiagonal(a_data).shape if blocked else a_data.shape
    if len(a_shape) < 2 or a_shape[-1] != n:
        raise ValueError(f"A must have shape [..., m, {n}] to match P, got {a_shape}")
    m = a_shape[-2]
    if q.ndim < 1 or q.shape[-1] != n:
        raise ValueError(f"q must have shape [..., {n}], got {q.shape}")
    for name, b in (("l", l), ("u", u)):
        if b.ndim < 1 or b.shape[-1] != m:
            raise ValueError(f"{name} must have shape [..., {m}] to match A, got {b.shape}")
    core = 3 if blocked else 2
    a_batch = a_data.shape[:-core]
    try:
        batch_shape = tuple(np.broadcast_shapes(P.shape[:-2], a_batch, q.shape[:-1],
                                                l.shape[:-1], u.shape[:-1]))
    except ValueError as err:
        raise ValueError(f"batch dimensions do not broadcast: P {P.shape}, A {a_shape}, "
                         f"q {q.shape}, l {l.shape}, u {u.shape}") from err
    batch = int(np.prod(batch_shape, dtype=int))
    def first(x, tail):
        return jnp.broadcast_to(x, batch_shape + tail).reshape((batch,) + tail)

    def last(x, tail):
        return jnp.moveaxis(first(x, tail), 0, -1)

    if P.ndim == 2 and not a_batch:      # shared: a batch axis of size 1
        P, a_data = P[None], a_data[..., None] if blocked else a_data[None]
    else:
        P = first(P, (n, n))
        a_data = (last if blocked else first)(a_data, a_data.shape[-core:])
    A = BlockDiagonal(a_data) if blocked else a_data
    x0 = y0 = None                       # a cold start
    if warm_start is not None:
        x0 = jnp.zeros((n, batch), dtype)
        y0 = jnp.zeros((m, batch), dtype)
        if not isinstance(warm_start, (tuple, list)) or len(warm_start) != 2:
            raise ValueError("warm_start must be a pair (x, y); y may be None")
        for name, w, size in (("x", warm_start[0], n), ("y", warm_start[1], m)):
            if w is None and name == "y":
                continue
            w = jnp.asarray(w, dtype)
            if w.ndim < 1 or w.shape[-1] != size:
                raise ValueError(f"warm_start {name} must have shape [..., {size}], got {w.shape}")
            try:
                np.broadcast_shapes(w.shape, batch_shape + (size,))
            except ValueError:
                raise ValueError(f"warm_start {name} must broadcast to {batch_shape + (size,)}, "
                                 f"got {w.shape}") from None
            w = last(w, (size,))
            if name == "x":
                x0 = w
            else:
                y0 = w
        cold = ~(jnp.isfinite(x0).all(0) & jnp.isfinite(y0).all(0))
        x0, y0 = jnp.where(cold, 0.0, x0), jnp.where(cold, 0.0, y0)
    return P, last(q, (n,)), A, last(l, (m,)), last(u, (m,)), x0, y0, batch_shape


def _matmul(M, x):
    """[1 | B, p, q] × [q, B] → [p, B]."""
    return M[0] @ x if M.shape[0] == 1 else jnp.einsum("bpq,qb->pb", M, x)


def _a_matvec(A, x):
    """A x for x [n, B]."""
    if isinstance(A, BlockDiagonal):
        k, r, c, _ = A.blocks.shape
        xr = x.reshape(k, c, -1)
        out = A.blocks[:, :, 0, :] * xr[:, None, 0, :]
        for j in range(1, c):
            out = out + A.blocks[:, :, j, :] * xr[:, None, j, :]
        return out.reshape(k * r, -1)
    return _matmul(A, x)


def _a_rmatvec(A, y):
    """Aᵀ y for y [m, B]."""
    if isinstance(A, BlockDiagonal):
        k, r, c, _ = A.blocks.shape
        yr = y.reshape(k, r, -1)
        out = A.blocks[:, 0, :, :] * yr[:, None, 0, :]
        for i in range(1, r):
            out = out + A.blocks[:, i, :, :] * yr[:, None, i, :]
        return out.reshape(k * c, -1)
    return A[0].T @ y if A.shape[0] == 1 else jnp.einsum("bpq,pb->qb", A, y)


def _a_gram(A, rho):
    """Aᵀ diag(rho) A as a dense [B', n, n] matrix, rho [m, 1 | B]."""
    if isinstance(A, BlockDiagonal):
        k, r, c, _ = A.blocks.shape
        grams = jnp.einsum("kiab,kib,kicb->bkac", A.blocks, rho.reshape(k, r, -1), A.blocks)
        eye = jnp.eye(k, dtype=grams.dtype)
        return jnp.einsum("bkac,kl->bkalc", grams, eye).reshape(-1, k * c, k * c)
    return jnp.einsum("bma,mb,bmc->bac", A, rho, A)


def _a_row_norms(A):
    """[m, B'] infinity norms of the rows of A."""
    if isinstance(A, BlockDiagonal):
        k, r, _, b = A.blocks.shape
        return jnp.max(jnp.abs(A.blocks), axis=2).reshape(k * r, b)
    return jnp.max(jnp.abs(A), axis=2, initial=0.0).T


def _a_col_norms(A):
    """[n, B'] infinity norms of the columns of A."""
    if isinstance(A, BlockDiagonal):
        k, _, c, b = A.blocks.shape
        return jnp.max(jnp.abs(A.blocks), axis=1).reshape(k * c, b)
    return jnp.max(jnp.abs(A), axis=1, initial=0.0).T


def _a_scale(A, E, D):
    """diag(E) A diag(D) for E [m, B'], D [n, B']."""
    if isinstance(A, BlockDiagonal):
        k, r, c, b = A.blocks.shape
        return BlockDiagonal(A.blocks * E.reshape(k, r, 1, -1) * D.reshape(k, 1, c, -1))
    return E.T[:, :, None] * A * D.T[:, None, :]


def _limit(v):
    """OSQP's limit_scaling: tiny norms leave a row/column unscaled, huge ones are capped."""
    v = jnp.where(v < MIN_SCALING, 1.0, v)
    return jnp.minimum(v, MAX_SCALING)


class _Scaling(NamedTuple):
    D: jax.Array      # [n, B'] variable scaling
    E: jax.Array      # [m, B'] constraint scaling
    c: jax.Array      # [B'] cost scaling


def _ruiz(P, A, q, iterations, shared):
    """Modified Ruiz equilibration of the KKT matrix with OSQP's cost scaling.

    In shared mode the cost scale uses the batch's mean ‖Dq‖∞. P's column norms are taken of
    c·D|P|D without forming it (one pass over |P| per norm; P is scaled once, at the end).
    Returns scaled P, A and the scaling.
    """
    b, n, _ = P.shape
    m = _a_row_norms(A).shape[0]
    magnitude = jnp.abs(P)
    D = jnp.ones((n, b), P.dtype)
    E = jnp.ones((m, b), P.dtype)
    c = jnp.ones((b,), P.dtype)

    def p_col_norms(D, c):
        """[n, b] max_i |c·D_i·P_ij·D_j| of each column j."""
        return c * D * jnp.max(magnitude * D.T[:, :, None], axis=1).T

    def one(_, carry):
        A, D, E, c = carry
        d = 1.0 / jnp.sqrt(_limit(jnp.maximum(p_col_norms(D, c), _a_col_norms(A))))
        e = 1.0 / jnp.sqrt(_limit(_a_row_norms(A)))
        A = _a_scale(A, e, d)
        D, E = D * d, E * e
        mean_col = _limit(jnp.mean(p_col_norms(D, c), axis=0))
        q_norm = jnp.max(jnp.abs(D * q), axis=0)
        q_norm = jnp.mean(q_norm, keepdims=True) if shared else q_norm
        gamma = 1.0 / _limit(jnp.maximum(mean_col, _limit(c * q_norm)))
        return A, D, E, c * gamma

    # A loop, not unrolled: each of the planner's solve sizes compiles its own copy.
    A, D, E, c = jax.lax.fori_loop(0, iterations, one, (A, D, E, c))
    P = c[:, None, None] * D.T[:, :, None] * P * D.T[:, None, :]
    return P, A, _Scaling(D, E, c)


# ---------------------------------------------------------------------------------------------
# The ADMM iteration and its checks, in the scaled space.


class _Data(NamedTuple):
    """A scaled problem: P̄ = cDPD, Ā = EAD (batch axis of size 1 when shared)."""
    P: jax.Array
    A: jax.Array | BlockDiagonal
    scaling: _Scaling


class _Iterate(NamedTuple):
    """ADMM iterate in the scaled space. The slack and the dual are carried in one vector
    v = z + y/ρ: z = Π_[l,u](v) and y = ρ(v − z), which OSQP's updates keep exact."""
    x: jax.Array        # [n, B]
    v: jax.Array        # [m, B]


class _Bounds(NamedTuple):
    q: jax.Array        # [n, B] scaled
    l: jax.Array        # [m, B] scaled
    u: jax.Array        # [m, B] scaled
    q_norm: jax.Array   # [B] ‖D⁻¹q̄‖∞ (= c‖q‖∞), for the dual tolerance
    scaled_q_norm: jax.Array  # [B] ‖q̄‖∞, for the ρ update


def _rho_vector(rho, row_type):
    """Per-row ρ [m, B']: RHO_MIN on free rows (2), 1e3·ρ on equalities (1), else ρ."""
    return jnp.where(row_type == 2, RHO_MIN,
                     jnp.where(row_type == 1, RHO_EQ_OVER_RHO_INEQ * rho, rho)).astype(rho.dtype)


def _kkt_inverse(data, rho_vec, sigma):
    """((P̄ + σI + Āᵀdiag(ρ)Ā)⁻¹ [B', n, n], factorised [B']) by Cholesky factorisation.

    Where the matrix is not positive definite (P not positive semidefinite) the factorisation
    fails: that problem's inverse is zero (its iterates stay finite) and ``factorised`` False."""
    n = data.P.shape[-1]
    eye = jnp.eye(n, dtype=data.P.dtype)
    chol = jnp.linalg.cholesky(data.P + sigma * eye + _a_gram(data.A, rho_vec))
    factorised = jnp.all(jnp.isfinite(chol), axis=(1, 2))
    inverse = jax.vmap(lambda L: jax.scipy.linalg.cho_solve((L, True), eye))(chol)
    return jnp.where(factorised[:, None, None], inverse, 0.0), factorised


def _slack_dual(v, rho_vec, bounds):
    z = jnp.clip(v, bounds.l, bounds.u)
    return z, rho_vec * (v - z)


def _admm_step(data, kkt_inv, rho_vec, bounds, it, settings):
    """One OSQP iteration (Algorithm 1 of the OSQP paper, reduced KKT system):

    x̃ = (P + σI + AᵀρA)⁻¹ (σx − q + Aᵀ(ρz − y)),  z̃ = Ax̃,  x ← αx̃ + (1 − α)x,
    z ← Π(αz̃ + (1 − α)z + y/ρ),  y ← y + ρ(αz̃ + (1 − α)z − z),  written on v = z + y/ρ.
    """
    a = settings.alpha
    x_tilde = _matmul(kkt_inv, _rhs(data, rho_vec, bounds, it, settings))
    z = jnp.clip(it.v, bounds.l, bounds.u)
    z_tilde = _a_matvec(data.A, x_tilde)
    return _Iterate(a * x_tilde + (1.0 - a) * it.x, it.v + a * (z_tilde - z))


def _rhs(data, rho_vec, bounds, it, settings):
    """[n, B] σx − q + Aᵀ(ρz − y) = σx − q + Aᵀρ(2z − v), z = Π(v): the right-hand side of
    an iteration's KKT system (:func:`_admm_step`)."""
    z = jnp.clip(it.v, bounds.l, bounds.u)
    return settings.sigma * it.x - bounds.q + _a_rmatvec(data.A, rho_vec * (2.0 * z - it.v))


class _Norms(NamedTuple):
    """[B] what a check needs of the chunk's last iterate (x, z, y) and of its last step (δx,
    δy), as infinity norms and two sums of scaled vectors (``/E``, ``/D``: of the unscaled
    ones). All but the last two come from one pass over the last step, XLA's
    (:func:`_step_norms`) or one kernel (``admm_kernel.norms``), in the order of the fields;
    :func:`_check` turns them into the check's tests."""
    primal: jax.Array        # ‖(Ax − z)/E‖∞, the unscaled primal residual
    dual: jax.Array          # ‖(Px + q + Aᵀy)/D‖∞, c × the unscaled dual residual
    ax: jax.Array            # ‖Ax/E‖∞
    z: jax.Array             # ‖z/E‖∞
    px: jax.Array            # ‖Px/D‖∞
    aty: jax.Array           # ‖Aᵀy/D‖∞
    scaled_primal: jax.Array  # ‖Ax − z‖∞ (the ρ update's ratio, in the scaled space)
    scaled_ax: jax.Array     # ‖Ax‖∞
    scaled_z: jax.Array      # ‖z‖∞
    scaled_dual: jax.Array   # ‖Px + q + Aᵀy‖∞
    scaled_px: jax.Array     # ‖Px‖∞
    scaled_aty: jax.Array    # ‖Aᵀy‖∞
    dy: jax.Array            # ‖E δy‖∞ of δy projected on the polar of the bounds' recession cone
    support: jax.Array       # uᵀ(δy)₊ + lᵀ(δy)₋ of that δy
    dx: jax.Array            # ‖D δx‖∞
    q_dx: jax.Array          # qᵀδx
    adx_max: jax.Array       # max of Aδx/E over the rows with a finite upper bound (or -inf)
    adx_min: jax.Array       # min of Aδx/E over the rows with a finite lower bound (or inf)
    objective: jax.Array     # 1/2 xᵀPx + qᵀx of the scaled problem (c × the unscaled one)
    aty_dy: jax.Array        # ‖Aᵀδy/D‖∞ (inf where no problem of the batch needs it)
    p_dx: jax.Array          # ‖Pδx/D‖∞ (inf where no problem of the batch needs it)


class _Check(NamedTuple):
    prim_res: jax.Array             # [B] unscaled ‖Ax − z‖∞
    dual_res: jax.Array             # [B] unscaled ‖Px + q + Aᵀy‖∞
    converged: jax.Array            # [B] bool
    ratio: jax.Array                # [B] normalised scaled primal over dual residual
    primal_infeasible: jax.Array    # [B] bool
    dual_infeasible: jax.Array      # [B] bool


def _inf(x):
    return jnp.max(jnp.abs(x), axis=0, initial=0.0)


def _recession(bounds):
    """[m, B] masks of the rows whose upper and lower bound is infinite."""
    return bounds.u >= INFINITY, bounds.l <= -INFINITY


def _polar_dy(delta_y, bounds):
    """δy projected on the polar of the recession cone of [l, u] (OSQP's primal test)."""
    upper_inf, lower_inf = _recession(bounds)
    return jnp.where(upper_inf & lower_inf, 0.0,
                     jnp.where(upper_inf, jnp.minimum(delta_y, 0.0),
                               jnp.where(lower_inf, jnp.maximum(delta_y, 0.0), delta_y)))


def _dual_step(before, after, rho_vec, bounds):
    """[m, B] δy = ρ((v − z) − (v₀ − z₀)) of the step ``before`` → ``after`` (y = ρ(v − z)),
    projected on the polar of the bounds' recession cone: exactly zero where v did not move,
    whatever the rounding of the products."""
    z, z_before = (jnp.clip(it.v, bounds.l, bounds.u) for it in (after, before))
    return _polar_dy(rho_vec * ((after.v - z) - (before.v - z_before)), bounds)


def _primal_candidate(dy, support, settings):
    """Problems that pass the cheap tests of OSQP's primal infeasibility certificate (the
    ``dy`` and ``support`` of :class:`_Norms`)."""
    return (dy > DIVISION_TOL) & (support < -settings.eps_prim_inf * dy)


def _dual_candidate(norms: _Norms, c, settings):
    """Problems that pass the cheap tests of OSQP's dual infeasibility certificate: δx is not
    tiny, qᵀδx < 0 and Aδx/E lies in the recession cone of [l, u] (within the tolerance)."""
    tol = settings.eps_dual_inf * norms.dx
    in_cone = (norms.adx_max <= tol) & (norms.adx_min >= -tol)
    return (norms.dx > DIVISION_TOL) & (norms.q_dx < -c * tol) & in_cone


def _unless_needed(needed, norm, like):
    """``norm()`` if some problem is ``needed``, else inf like ``like`` (the product is
    skipped)."""
    return jax.lax.cond(jnp.any(needed), norm, lambda: jnp.full_like(like, jnp.inf))


def _norms(data, rho_vec, bounds, before, after, settings, kernel: bool) -> _Norms:
    """The :class:`_Norms` of a chunk ending with the iterates ``before`` → ``after``: one pass
    over them by XLA or, with ``kernel``, by ``admm_kernel.norms``, then the certificates'
    products where some problem needs them."""
    Px = _matmul(data.P, after.x)
    if kernel:
        step = tuple(admm_kernel.norms(Px, data.A.blocks, data.scaling, rho_vec, bounds, before,
                                       after, infinity=INFINITY,
                                       interpret=jax.default_backend() != "gpu"))
    else:
        step = _step_norms(data, rho_vec, bounds, before, after, Px)
    norms = _Norms(**dict(zip(admm_kernel.NORM_FIELDS, step, strict=True)), aty_dy=None,
                   p_dx=None)
    if not settings.detect_infeasibility:
        # Values that pass no certificate's first test (XLA then drops the work behind them).
        zero = jnp.zeros_like(bounds.q_norm)
        return norms._replace(dy=zero, support=zero, dx=zero, q_dx=zero, adx_max=zero,
                              adx_min=zero, aty_dy=zero + jnp.inf, p_dx=zero + jnp.inf)
    D, _, c = data.scaling

    def aty_dy():
        return _inf(_a_rmatvec(data.A, _dual_step(before, after, rho_vec, bounds)) / D)

    # The products of the certificates' last tests (Aᵀδy; Pδx, a matrix product in shared
    # mode) only where some problem passed the cheap ones.
    return norms._replace(
        aty_dy=_unless_needed(_primal_candidate(norms.dy, norms.support, settings), aty_dy,
                              norms.dy),
        p_dx=_unless_needed(_dual_candidate(norms, c, settings),
                            lambda: _inf(_matmul(data.P, after.x - before.x) / D), norms.dx))


def _step_norms(data, rho_vec, bounds, before, after, Px) -> tuple:
    """XLA's pass of :func:`_norms`: the fields of :class:`_Norms` but ``aty_dy`` and
    ``p_dx``, given P̄x of ``after.x``."""
    D, E, _ = data.scaling
    z, y = _slack_dual(after.v, rho_vec, bounds)
    Ax = _a_matvec(data.A, after.x)
    Aty = _a_rmatvec(data.A, y)
    dual = Px + bounds.q + Aty
    delta_x = after.x - before.x
    dy = _dual_step(before, after, rho_vec, bounds)
    upper_inf, lower_inf = _recession(bounds)
    support = jnp.sum(jnp.where(upper_inf, 0.0, bounds.u) * jnp.maximum(dy, 0.0)
                      + jnp.where(lower_inf, 0.0, bounds.l) * jnp.minimum(dy, 0.0), axis=0)
    Adx = _a_matvec(data.A, delta_x) / E
    adx_max = jnp.max(jnp.where(upper_inf, -jnp.inf, Adx), axis=0)
    adx_min = jnp.min(jnp.where(lower_inf, jnp.inf, Adx), axis=0)
    return (_inf((Ax - z) / E), _inf(dual / D), _inf(Ax / E), _inf(z / E), _inf(Px / D),
            _inf(Aty / D), _inf(Ax - z), _inf(Ax), _inf(z), _inf(dual), _inf(Px), _inf(Aty),
            _inf(E * dy), support, _inf(D * delta_x), jnp.sum(bounds.q * delta_x, axis=0),
            adx_max, adx_min, _scaled_objective(bounds, after.x, Px))


def _check(norms: _Norms, bounds, c, settings) -> _Check:
    """OSQP's termination test on the unscaled residuals, the ratio of the ρ update, and the
    infeasibility certificates, from a chunk's :class:`_Norms`."""
    prim_res = norms.primal
    dual_res = norms.dual / c
    eps_prim = settings.eps_abs + settings.eps_rel * jnp.maximum(norms.ax, norms.z)
    eps_dual = settings.eps_abs + settings.eps_rel / c * jnp.maximum(
        jnp.maximum(norms.px, norms.aty), bounds.q_norm)
    converged = (prim_res <= eps_prim) & (dual_res <= eps_dual)
    prim = norms.scaled_primal / (jnp.maximum(norms.scaled_ax, norms.scaled_z) + DIVISION_TOL)
    dual = norms.scaled_dual / (jnp.maximum(jnp.maximum(norms.scaled_px, norms.scaled_aty),
                                            bounds.scaled_q_norm) + DIVISION_TOL)
    primal_infeasible = (_primal_candidate(norms.dy, norms.support, settings)
                         & (norms.aty_dy < settings.eps_prim_inf * norms.dy))
    dual_infeasible = (_dual_candidate(norms, c, settings)
                       & (norms.p_dx < c * settings.eps_dual_inf * norms.dx))
    return _Check(prim_res, dual_res, converged, prim / (dual + DIVISION_TOL), primal_infeasible,
                  dual_infeasible)


def _scaled_objective(bounds, x, Px):
    """[B] 1/2 xᵀP̄x + q̄ᵀx of the scaled problem at x, given P̄x (c × the unscaled objective)."""
    return jnp.sum(0.5 * x * Px + bounds.q * x, axis=0)


# ---------------------------------------------------------------------------------------------
# The solve loop.


class _Loop(NamedTuple):
    it: _Iterate           # [n | m, B]
    rho: jax.Array         # [B'] (B' = 1 when shared)
    kkt_inv: jax.Array     # [B', n, n]
    status: jax.Array      # [B] int32, -1 while running
    iterations: jax.Array  # [B] int32
    count: jax.Array       # [] iterations run by the loop
    prim_res: jax.Array    # [B] unscaled residuals of the last check of each problem's iterate
    dual_res: jax.Array    # [B]
    objective: jax.Array   # [B] scaled objective of each problem's iterate (its last check's)


class _Problem(NamedTuple):
    """The scaled problem the loop iterates on."""
    data: _Data
    bounds: _Bounds
    row_type: jax.Array    # [m, B'] 0 inequality, 1 equality, 2 free


def _sanitise(P, q, A, l, u):
    """Validity of each problem; invalid data is replaced by a harmless zero problem."""
    blocked = isinstance(A, BlockDiagonal)
    a_finite = (jnp.isfinite(A.blocks).reshape(-1, A.blocks.shape[-1]).all(axis=0) if blocked
                else jnp.isfinite(A).all(axis=(1, 2)))
    finite_data = jnp.isfinite(P).all(axis=(1, 2)) & a_finite         # [B']
    valid = (finite_data & jnp.isfinite(q).all(0) & ~jnp.isnan(l).any(0) & ~jnp.isnan(u).any(0))
    crossed = valid & (l > u).any(0)
    ok = valid & ~crossed
    q = jnp.where(ok, q, 0.0)
    l = jnp.where(ok, jnp.clip(l, -INFINITY, INFINITY), -INFINITY)
    u = jnp.where(ok, jnp.clip(u, -INFINITY, INFINITY), INFINITY)
    P = jnp.where(finite_data[:, None, None], P, 0.0)
    A = (BlockDiagonal(jnp.where(finite_data, A.blocks, 0.0)) if blocked
         else jnp.where(finite_data[:, None, None], A, 0.0))
    status = jnp.where(~valid, Status.NON_FINITE_INPUT,
                       jnp.where(crossed, Status.PRIMAL_INFEASIBLE, -1)).astype(jnp.int32)
    return P, q, A, l, u, status


def _masked(mask, new, old):
    return jax.tree.map(lambda a, b: jnp.where(mask, a, b), new, old)


def _use_kernel(settings: Settings, data: _Data, batch: int) -> bool:
    """Whether the iterations of a level of ``batch`` problems run :func:`admm_kernel.step`
    (``Settings.iteration_kernel``)."""
    if settings.iteration_kernel == "xla":
        return False
    reason = (admm_kernel.supported(data.A.blocks) if isinstance(data.A, BlockDiagonal)
              else "A is dense")
    if settings.iteration_kernel == "pallas":
        if reason:
            raise ValueError(f"iteration_kernel='pallas' cannot run this solve: {reason}")
        return True
    return reason is None and jax.default_backend() == "gpu" and batch >= LARGE_BATCH


def _chunk(data: _Data, kkt_inv, rho_vec, bounds: _Bounds, it: _Iterate, running,
           active_steps, settings: Settings, kernel: bool) -> tuple[_Iterate, _Norms]:
    """``check_termination`` iterations (:func:`_admm_step`) of the ``running`` problems, of
    which the first ``active_steps`` take effect (None: all), and the check's :class:`_Norms`.
    An iteration is XLA operations, or with ``kernel`` two kernels: the KKT product and
    :func:`admm_kernel.step`, which also forms the next iteration's right-hand side."""
    steps = settings.check_termination

    def advance(current, rhs):
        if not kernel:
            return _admm_step(data, kkt_inv, rho_vec, bounds, current, settings), None
        (x, v), rhs = admm_kernel.step(
            _matmul(kkt_inv, rhs), data.A.blocks, rho_vec, bounds, current,
            alpha=settings.alpha, sigma=settings.sigma,
            interpret=jax.default_backend() != "gpu")
        return _Iterate(x, v), rhs

    def one(i, carry):
        new = advance(*carry)
        return new if active_steps is None else _masked(i < active_steps, new, carry)
    start = (it, _rhs(data, rho_vec, bounds, it, settings) if kernel else None)
    before = jax.lax.fori_loop(0, steps - 1, one, start, unroll=settings.unroll)
    after, _ = one(steps - 1, before)
    return _masked(running, after, it), _norms(data, rho_vec, bounds, before[0], after,
                                               settings, kernel)


def _run(problem: _Problem, loop: _Loop, settings: Settings, shared: bool,
         until_running: int) -> _Loop:
    """ADMM chunks until every problem has stopped, max_iter is reached, or at most
    ``until_running`` problems still run."""
    data, bounds, row_type = problem
    kernel = _use_kernel(settings, data, loop.status.shape[0])

    def kkt_inverse(rho):
        return _kkt_inverse(data, _rho_vector(rho, row_type), settings.sigma)

    def refactorise(change, rho, loop):
        inverse, factorised = kkt_inverse(rho)
        return jnp.where(change[:, None, None], inverse, loop.kkt_inv), change & ~factorised

    def run_chunk(loop, rho_vec, active_steps):
        """check_termination iterations of the running problems, of which the first
        ``active_steps`` take effect: the new iterate and the check's :class:`_Norms`."""
        return _chunk(data, loop.kkt_inv, rho_vec, bounds, loop.it, loop.status < 0,
                      active_steps, settings, kernel)

    def adapt_rho(loop, it, chk, status, rho_vec):
        ratio = chk.ratio
        still = status < 0
        if shared:
            # The batch's ρ follows the geometric mean of its running problems' ratios.
            weight = still.astype(ratio.dtype)
            mean_log = jnp.sum(weight * jnp.log(ratio + DIVISION_TOL)) / jnp.maximum(
                jnp.sum(weight), 1.0)
            estimate = loop.rho * jnp.exp(0.5 * mean_log)
            still = jnp.any(still, keepdims=True)
        else:
            estimate = loop.rho * jnp.sqrt(ratio)
        estimate = jnp.clip(estimate, RHO_MIN, RHO_MAX)
        change = still & ((estimate > loop.rho * settings.adaptive_rho_tolerance)
                          | (estimate < loop.rho / settings.adaptive_rho_tolerance))
        rho = jnp.where(change, estimate, loop.rho)
        kkt_inv, failed = jax.lax.cond(jnp.any(change), lambda: refactorise(change, rho, loop),
                                       lambda: (loop.kkt_inv, jnp.zeros_like(change)))
        # A failed refactorisation (non-convex P) stops the problem with that status.
        status = jnp.where((status < 0) & failed, Status.NON_CONVEX, status).astype(jnp.int32)
        # z and y stay as they are; v = z + y/ρ is re-expressed with the new ρ.
        z, y = _slack_dual(it.v, rho_vec, bounds)
        return rho, kkt_inv, _Iterate(it.x, z + y / _rho_vector(rho, row_type)), status

    def body(loop):
        rho_vec = _rho_vector(loop.rho, row_type)
        remaining = settings.max_iter - loop.count
        if settings.max_iter % settings.check_termination == 0:   # every chunk is whole
            it, norms = run_chunk(loop, rho_vec, None)
        else:
            it, norms = jax.lax.cond(remaining >= settings.check_termination,
                                     lambda: run_chunk(loop, rho_vec, None),
                                     lambda: run_chunk(loop, rho_vec, remaining))
        running = loop.status < 0
        ran = jnp.minimum(settings.check_termination, remaining)
        count = loop.count + ran
        iterations = jnp.where(running, loop.iterations + ran, loop.iterations)
        chk = _check(norms, bounds, data.scaling.c, settings)
        status = jnp.where(chk.converged, Status.SOLVED,
                           jnp.where(chk.primal_infeasible, Status.PRIMAL_INFEASIBLE,
                                     jnp.where(chk.dual_infeasible, Status.DUAL_INFEASIBLE, -1)))
        status = jnp.where(running, status, loop.status).astype(jnp.int32)
        prim_res, dual_res, objective = _masked(
            running, (chk.prim_res, chk.dual_res, norms.objective),
            (loop.prim_res, loop.dual_res, loop.objective))
        if not settings.adaptive_rho:
            return _Loop(it, loop.rho, loop.kkt_inv, status, iterations, count, prim_res,
                         dual_res, objective)
        # No ρ update after the last iteration: its factorisation would never be used.
        due = ((count % settings.adaptive_rho_interval == 0) & (count < settings.max_iter)
               & jnp.any(status < 0))
        rho, kkt_inv, it, status = jax.lax.cond(
            due, lambda: adapt_rho(loop, it, chk, status, rho_vec),
            lambda: (loop.rho, loop.kkt_inv, it, status))
        return _Loop(it, rho, kkt_inv, status, iterations, count, prim_res, dual_res,
                     objective)

    def cond(loop):
        running = jnp.sum(loop.status < 0)
        return (running > until_running) & (loop.count < settings.max_iter)

    return jax.lax.while_loop(cond, body, loop)


def _result(problem: _Problem, loop: _Loop) -> Solution:
    """The unscaled solution (batch-last fields) of a finished loop (its residuals are those
    of the loop's last check, which every problem's final iterate had)."""
    data, bounds, row_type = problem
    D, E, c = data.scaling
    z, y = _slack_dual(loop.it.v, _rho_vector(loop.rho, row_type), bounds)
    status = jnp.where(loop.status < 0, Status.MAX_ITER_REACHED, loop.status).astype(jnp.int32)
    return Solution(x=D * loop.it.x, y=E * y / c, z=z / E, status=status,
                    iterations=loop.iterations, objective=loop.objective / c,
                    prim_res=loop.prim_res, dual_res=loop.dual_res)


def _take(problem: _Problem, loop: _Loop, index, batch: int) -> tuple[_Problem, _Loop]:
    """The problems ``index`` of a batch of ``batch``: of every per-problem array (batch-last
    vectors and blocks, batch-first dense matrices; shared data, of batch axis 1, stay)."""
    def vector(a):
        return a[..., index] if a.ndim and a.shape[-1] == batch else a

    def matrix(a):
        return a[index] if a.shape[0] == batch else a

    data = problem.data
    A = jax.tree.map(vector, data.A) if isinstance(data.A, BlockDiagonal) else matrix(data.A)
    taken = _Problem(_Data(matrix(data.P), A, jax.tree.map(vector, data.scaling)),
                     jax.tree.map(vector, problem.bounds), vector(problem.row_type))
    vectors = jax.tree.map(vector, loop._replace(kkt_inv=None))
    return taken, vectors._replace(kkt_inv=matrix(loop.kkt_inv))


def _put(tree, index, values, batch):
    return jax.tree.map(lambda a, v: a.at[..., index].set(v) if a.ndim and a.shape[-1] == batch
                        else a, tree, values)


def stable_partition(first: jax.Array) -> jax.Array:
    """[B] the permutation that puts the entries where ``first`` [B] (bool) holds before the
    others, each group in its order: ``jnp.argsort(~first, stable=True)``, by two running
    counts and one scatter instead of XLA's comparison sort (on a 2-core CPU at 245,760
    entries 3.3 against 45 ms, at 1,920 90 against 300 µs)."""
    ones = first.astype(jnp.int32)
    position = jnp.where(first, jnp.cumsum(ones) - 1, jnp.sum(ones) + jnp.cumsum(1 - ones) - 1)
    order = jnp.arange(first.shape[0], dtype=jnp.int32)
    return jnp.zeros_like(order).at[position].set(order, unique_indices=True)


def _finish(problem: _Problem, loop: _Loop, settings: Settings, shared: bool, batch: int,
            first_level: bool = False) -> Solution:
    """Runs ``loop`` to the end and returns its batch-last result. Once at most
    ``tail_fraction`` (``large_tail_fraction`` from ``LARGE_BATCH`` problems) of the batch
    still runs, those problems carry on as a batch of their own (the batch's slowest decide
    how long it runs, and a smaller batch costs less per iteration), and so on while a tail
    holds at least ``MIN_TAIL`` problems (the first tail is always split off); each level is
    one more compiled loop."""
    fraction = settings.large_tail_fraction if batch >= LARGE_BATCH else settings.tail_fraction
    tail = int(batch * fraction)
    split = 0 < tail < batch and (first_level or tail >= MIN_TAIL)
    loop = _run(problem, loop, settings, shared, until_running=tail if split else 0)
    result = _result(problem, loop)
    if not split:
        return result
    index = stable_partition(loop.status < 0)[:tail]     # the running ones first
    sub_problem, sub_loop = _take(problem, loop, index, batch)
    return _put(result, index, _finish(sub_problem, sub_loop, settings, shared, tail), batch)


@functools.partial(jax.jit, static_argnames=("settings",))
def _solve(P, q, A, l, u, x0, y0, *, settings: Settings) -> Solution:
    with jax.default_matmul_precision(settings.matmul_precision):
        return _solve_scaled(P, q, A, l, u, x0, y0, settings)


def _solve_scaled(P, q, A, l, u, x0, y0, settings: Settings) -> Solution:
    problem, loop = _setup(P, q, A, l, u, x0, y0, settings)
    result = _finish(problem, loop, settings, P.shape[0] == 1, q.shape[1], first_level=True)
    return jax.tree.map(lambda a: a.T, result)


def _setup(P, q, A, l, u, x0, y0, settings: Settings) -> tuple[_Problem, _Loop]:
    """The scaled problem of a batch-last solve and its first loop state: the bounds checked,
    the Ruiz scaling, ρ, the warm start and the first factorisation."""
    shared = P.shape[0] == 1
    batch = q.shape[1]
    P, q, A, l, u, status0 = _sanitise(P, q, A, l, u)
    Ps, As, scaling = _ruiz(P, A, q, settings.scaling, shared)
    data = _Data(Ps, As, scaling)
    D, E, c = scaling
    free = (l <= -INFINITY) & (u >= INFINITY)
    scaled_q = c * D * q
    bounds = _Bounds(scaled_q, jnp.where(l <= -INFINITY, -INFINITY, E * l),
                     jnp.where(u >= INFINITY, INFINITY, E * u), c * _inf(q), _inf(scaled_q))
    equality = (bounds.u - bounds.l) < RHO_TOL
    if shared:
        # One ρ vector for the batch: a row is special only if it is so in every problem.
        free, equality = free.all(1, keepdims=True), equality.all(1, keepdims=True)
    problem = _Problem(data, bounds, jnp.where(free, 2, jnp.where(equality, 1, 0)))
    rho = jnp.full(c.shape, settings.rho, q.dtype)
    rho_vec = _rho_vector(rho, problem.row_type)

    # Warm start: x̄ = D⁻¹x, ȳ = cE⁻¹y, z̄ = Π(Āx̄), carried as v = z̄ + ȳ/ρ (cold, x0 None:
    # v = Π(0)). The objective is that of x̄ until a check replaces it.
    zeros = jnp.zeros(batch, q.dtype)
    if x0 is None:
        xs, v0, objective = jnp.zeros_like(q), jnp.clip(0.0, bounds.l, bounds.u), zeros
    else:
        xs = x0 / D
        v0 = jnp.clip(_a_matvec(As, xs), bounds.l, bounds.u) + (c * y0 / E) / rho_vec
        objective = _scaled_objective(bounds, xs, _matmul(Ps, xs))
    kkt_inv, convex = _kkt_inverse(data, rho_vec, settings.sigma)
    status0 = jnp.where((status0 < 0) & ~convex, Status.NON_CONVEX, status0).astype(jnp.int32)
    return problem, _Loop(_Iterate(xs, v0), rho, kkt_inv, status0, jnp.zeros(batch, jnp.int32),
                          jnp.zeros((), jnp.int32), zeros, zeros, objective)
