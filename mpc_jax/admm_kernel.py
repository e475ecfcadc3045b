"""The ADMM iterations between two termination checks, and the check's norms, as one GPU
kernel (Pallas on Triton).

Run by XLA, one iteration of :mod:`mpc_jax.admm` is a chain of kernels (the clip, the Aᵀ
product, the KKT product, the A product, the updates), each of which reads its operands from
and writes its result to the device memory, and the check after them is as many again; at the
planner's batch sizes the chain is launch-bound, at large batches memory-bound. Here the
``check_termination`` iterations of a shared-mode solve with a block-diagonal A run in one
kernel: each program takes ``block`` problems (columns), reads their bounds and iterate once,
keeps the iterate on the chip for all the iterations, writes it once and with it the 20 norms
of ``admm._Norms`` that the check needs (the residuals, the ρ update's ratio and the
infeasibility certificates' tests) and the objective.

Layout. With A = blockdiag(Ā_0, …, Ā_{K-1}) of blocks [r, c], variable j·… of block k is
x[k·c + j] and row i of block k is v[k·r + i]. The kernel works on the planes x_j = x[j::c]
and v_i = v[i::r], each [K, block]: the A products are then 2·r·c multiply-adds of planes
scaled by the [K] entries Ā[:, i, j], and the KKT product is c² matrix products of [K, K]
blocks of the inverse with [K, block] planes. K must be a power of two of at least 16
(Triton's block shapes; the paper's horizon gives K = 4 feet × 16 steps = 64).

Status: it compiles and agrees with the XLA path, but it is slower. On an H200 (JAX 0.11.2),
16 problems a program, 4 warps and ``highest`` products: 4.6 ms against XLA's 0.67 ms for ten
iterations and the check at batch 1,920. On an H100 (``mcts_gait.bench_qp.kernel_tuning``, the
grid that ``mcts-gait bench all --device gpu --kernel`` times): ``highest`` 7.7 ms (32 problems, 4
warps) and 6.0 ms (16, 4, ``reread``); ``TF32_TF32_F32_X3`` 0.95 ms (16, 4), 0.99 ms with
``reread`` and 1.10 ms (32, 8, ``reread``), against XLA's 0.67 ms. The ``highest`` float32
dots are the main cost (Triton computes them with FMAs on the CUDA cores): on the tensor cores
the kernel is eight times faster, but still 1.4× slower than XLA's chain, so
``admm.Settings.iteration_kernel`` defaults to 'xla'. To run it, pass
``matmul_precision='TF32_TF32_F32_X3'`` with it.

The arithmetic is that of ``admm._admm_step`` and ``admm._norms`` term by term; only the
summation order of the matrix products and sums differs, so the results agree to float32
rounding, not bit for bit. The two products that ``admm._norms`` skips unless some problem
needs them (Aᵀδy, Pδx) are always computed here.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pallas_triton

MIN_BLOCKS = 16           # Triton's smallest matrix-product dimension
BLOCK = 32                # problems (columns) per program
WARPS = 4
PRELOAD = False           # q, l, u read at every iteration
REREAD = False            # the KKT inverse's blocks read where the compiler puts them
INFINITY = 1e20           # admm.INFINITY: bounds at or beyond it are infinite
NORMS = 20                # the fields of admm._Norms, in order


def supported(kkt_inv: jax.Array, blocks: jax.Array) -> str | None:
    """Why the kernel cannot run this solve (None: it can).

    Args:
      kkt_inv: [B', n, n] KKT inverse (shared: B' = 1).
      blocks: [K, r, c, B'] the scaled diagonal blocks of A.
    """
    k = blocks.shape[0]
    if kkt_inv.shape[0] != 1 or blocks.shape[-1] != 1:
        return "P and A are batched (the kernel shares one KKT inverse)"
    if kkt_inv.dtype != jnp.float32:
        return f"dtype {kkt_inv.dtype} (the kernel computes in float32)"
    if k < MIN_BLOCKS or k & (k - 1):
        return f"{k} blocks in A (the kernel needs a power of two of at least {MIN_BLOCKS})"
    return None


def precision(name: str):
    """The ``jax.lax`` precision of the kernel's matrix products for a ``matmul_precision``
    name of ``admm.Settings`` ('highest': full float32; 'default'/'high': TF32 tensor cores;
    a ``DotAlgorithmPreset`` name such as 'TF32_TF32_F32_X3': that algorithm)."""
    if name in ("default", "high", "highest"):
        return jax.lax.Precision[name.upper()]
    return jax.lax.DotAlgorithmPreset[name]


def _index(i: int) -> jax.Array:
    """A plane index as a scalar array (Pallas's interpreter takes no Python ints in .at)."""
    return jnp.asarray(i, jnp.int32)


def _kernel(active_ref, running_ref, kkt_ref, p_ref, a_ref, rho_ref, d_ref, e_ref, q_ref, l_ref,
            u_ref, x_ref, v_ref, x_out_ref, v_out_ref, norms_ref, *, batch: int, steps: int,
            alpha: float, sigma: float, eps_dual_inf: float, dot_precision, preload: bool,
            reread: bool):
    """One program: ``steps`` iterations of its ``block`` problems (columns; those past
    ``batch`` are neither read nor written), of which the first ``active_ref[0]`` take effect
    and only for the running ones, then the check's norms. Column refs are [K, width, block]
    views of the [K·width, B] vectors; q, l and u are read once (``preload``) or at every
    iteration (from the cache: fewer registers). With ``reread`` the KKT inverse's blocks are
    read at every iteration from an address that depends on the iteration (``active_ref[1]``
    is 0, which the compiler cannot know), so that they are not hoisted out of the loop into
    registers (c² [K, K] blocks: 288 registers a thread at K = 64 and 4 warps)."""
    r, c = a_ref.shape[0], a_ref.shape[1]
    block = x_ref.shape[-1]
    columns = pl.program_id(0) * block + jnp.arange(block) < batch
    inside = columns[None, :]

    def load(ref, plane):                          # [K, block] plane of a column ref
        return pallas_triton.load(ref.at[:, _index(plane), :], mask=inside, other=0.0)

    def store(ref, planes):
        for index, plane in enumerate(planes):
            pallas_triton.store(ref.at[:, _index(index), :], plane, mask=inside)

    def a(i, j):                                   # [K, 1] entries (i, j) of the blocks
        return a_ref[i, j, :][:, None]

    def times_a(x):                                # A x: r planes of c
        return [sum((a(i, j) * x[j] for j in range(1, c)), a(i, 0) * x[0]) for i in range(r)]

    def times_a_transposed(y):                     # Aᵀ y: c planes of r
        return [sum((a(i, j) * y[i] for i in range(1, r)), a(0, j) * y[0]) for j in range(c)]

    def times(matrix_ref, x, offset=0):            # [c, c] blocks of [K, K] times c planes
        def product(j, jj):                         # (offset: 0, at a run-time address)
            return jnp.dot(matrix_ref[j + offset, jj], x[jj], precision=dot_precision,
                           preferred_element_type=jnp.float32)
        return [sum((product(j, jj) for jj in range(1, c)), product(j, 0)) for j in range(c)]

    def bounds():
        return ([load(q_ref, j) for j in range(c)], [load(l_ref, i) for i in range(r)],
                [load(u_ref, i) for i in range(r)])

    kept = bounds() if preload else None

    def slack(v, l, u):                            # z = Π_[l,u](v)
        return [jnp.minimum(jnp.maximum(v[i], l[i]), u[i]) for i in range(r)]

    def slack_dual(v, l, u):                       # admm._slack_dual
        z = slack(v, l, u)
        return z, [rho_ref[i, :][:, None] * (v[i] - z[i]) for i in range(r)]

    def step(t, state):                            # admm._admm_step
        x, v = state
        q, l, u = kept or bounds()
        z = slack(v, l, u)
        w = [rho_ref[i, :][:, None] * (2.0 * z[i] - v[i]) for i in range(r)]
        rhs = [sigma * x[j] - q[j] + aty for j, aty in enumerate(times_a_transposed(w))]
        x_tilde = times(kkt_ref, rhs, jnp.bitwise_and(t, active_ref[1]) if reread else 0)
        z_tilde = times_a(x_tilde)
        keep = t < active_ref[0]
        return ([jnp.where(keep, alpha * x_tilde[j] + (1.0 - alpha) * x[j], x[j])
                 for j in range(c)],
                [jnp.where(keep, v[i] + alpha * (z_tilde[i] - z[i]), v[i]) for i in range(r)])

    start = ([load(x_ref, j) for j in range(c)], [load(v_ref, i) for i in range(r)])
    before = jax.lax.fori_loop(0, steps - 1, step, start)
    after = step(steps - 1, before)
    running = (pallas_triton.load(running_ref, mask=columns, other=0) != 0)[None, :]
    for ref, new, old in ((x_out_ref, after[0], start[0]), (v_out_ref, after[1], start[1])):
        store(ref, [jnp.where(running, new[index], old[index]) for index in range(len(new))])

    # admm._norms of the last iterate and of the last step.
    q, l, u = bounds()
    d = [d_ref[j, :][:, None] for j in range(c)]
    e = [e_ref[i, :][:, None] for i in range(r)]
    x = after[0]
    z, y = slack_dual(after[1], l, u)
    ax, px, aty = times_a(x), times(p_ref, x), times_a_transposed(y)
    dual = [px[j] + q[j] + aty[j] for j in range(c)]

    def norm(planes, scale=None):                  # [block] ‖·‖∞ of planes (÷ scale)
        values = [jnp.max(jnp.abs(p if scale is None else p / scale[k]), axis=0)
                  for k, p in enumerate(planes)]
        return functools.reduce(jnp.maximum, values)

    def total(planes):                             # [block] sum over planes and rows
        return functools.reduce(jnp.add, [jnp.sum(p, axis=0) for p in planes])

    residual = [ax[i] - z[i] for i in range(r)]
    delta_x = [x[j] - before[0][j] for j in range(c)]
    z_before = slack(before[1], l, u)
    upper_inf = [u[i] >= INFINITY for i in range(r)]
    lower_inf = [l[i] <= -INFINITY for i in range(r)]
    dy = []
    for i in range(r):                             # admm._polar_dy
        # ρ((v − z) − (v' − z')): zero where the step is (ρ(v − z) − ρ(v' − z') would leave
        # the rounding of a fused multiply-add).
        delta = rho_ref[i, :][:, None] * ((after[1][i] - z[i]) - (before[1][i] - z_before[i]))
        dy.append(jnp.where(upper_inf[i] & lower_inf[i], 0.0,
                            jnp.where(upper_inf[i], jnp.minimum(delta, 0.0),
                                      jnp.where(lower_inf[i], jnp.maximum(delta, 0.0), delta))))
    support = total([jnp.where(upper_inf[i], 0.0, u[i]) * jnp.maximum(dy[i], 0.0)
                     + jnp.where(lower_inf[i], 0.0, l[i]) * jnp.minimum(dy[i], 0.0)
                     for i in range(r)])
    dx = norm([d[j] * delta_x[j] for j in range(c)])
    tol = (eps_dual_inf * dx)[None, :]
    a_dx = times_a(delta_x)
    in_cone = functools.reduce(jnp.minimum, [jnp.min(jnp.where(
        (upper_inf[i] | (a_dx[i] / e[i] <= tol)) & (lower_inf[i] | (a_dx[i] / e[i] >= -tol)),
        1.0, 0.0), axis=0) for i in range(r)])
    norms = (norm(residual, e), norm(dual, d), norm(ax, e), norm(z, e), norm(px, d),
             norm(aty, d), norm(residual), norm(ax), norm(z), norm(dual), norm(px), norm(aty),
             norm([e[i] * dy[i] for i in range(r)]),
             support, norm(times_a_transposed(dy), d), dx,
             total([q[j] * delta_x[j] for j in range(c)]), in_cone,
             norm(times(p_ref, delta_x), d),
             total([0.5 * x[j] * px[j] + q[j] * x[j] for j in range(c)]))
    for index, value in enumerate(norms):
        pallas_triton.store(norms_ref.at[_index(index), :], value, mask=columns)


@functools.partial(jax.jit, static_argnames=("steps", "alpha", "sigma", "eps_dual_inf",
                                             "matmul_precision", "interpret", "block", "warps",
                                             "preload", "reread"))
def chunk(kkt_inv: jax.Array, data, rho_vec: jax.Array, bounds, it, running: jax.Array,
          active: jax.Array, *, steps: int, alpha: float, sigma: float, eps_dual_inf: float,
          matmul_precision: str = "highest", interpret: bool = False, block: int = BLOCK,
          warps: int = WARPS, preload: bool = PRELOAD, reread: bool = REREAD):
    """``steps`` ADMM iterations (``admm._admm_step``) of a shared-mode batch and the norms
    of the check after them (``admm._norms``), in one kernel.

    Args:
      kkt_inv: [1, n, n] the shared inverse of P̄ + σI + Āᵀdiag(ρ)Ā (n = K·c).
      data: ``admm._Data``: P̄ [1, n, n], Ā a ``BlockDiagonal`` of blocks [K, r, c, 1]
        (m = K·r), the scaling D [n, 1], E [m, 1] and c.
      rho_vec: [m, 1] per-row ρ.
      bounds: ``admm._Bounds``: the scaled q [n, B], l and u [m, B].
      it: ``admm._Iterate``, x [n, B] and v [m, B].
      running: [B] bool, the problems that iterate (the others keep their iterate).
      active: [] int32, the iterations that take effect (the rest leave the iterate as is).
      steps: iterations (at least 1); alpha, sigma, eps_dual_inf: ``admm.Settings``.
      matmul_precision: see :func:`precision`. interpret: run the kernel in Pallas's
        interpreter (any device; for tests). block, warps, preload: problems per program,
        warps per program and whether q, l, u stay in registers (GPU tuning choices).

    Returns:
      ((x [n, B], v [m, B]) the new iterate, norms [20, B] the fields of ``admm._Norms``).
    """
    k, r, c, _ = data.A.blocks.shape
    batch = it.x.shape[1]

    def blocks_of(matrix):                                    # [1, n, n] -> [c, c, K, K]
        return matrix[0].reshape(k, c, k, c).transpose(1, 3, 0, 2)

    shared = (blocks_of(kkt_inv), blocks_of(data.P), data.A.blocks[..., 0].transpose(1, 2, 0),
              rho_vec[:, 0].reshape(k, r).T, data.scaling.D[:, 0].reshape(k, c).T,
              data.scaling.E[:, 0].reshape(k, r).T)
    vectors = tuple(a.reshape(k, -1, batch) for a in (bounds.q, bounds.l, bounds.u, it.x, it.v))

    def whole(shape):
        return pl.BlockSpec(shape, lambda p: (0,) * len(shape))

    def columns(width):
        return pl.BlockSpec((k, width, block), lambda p: (0, 0, p))

    kernel = functools.partial(_kernel, batch=batch, steps=steps, alpha=alpha, sigma=sigma,
                               eps_dual_inf=eps_dual_inf,
                               dot_precision=precision(matmul_precision), preload=preload,
                               reread=reread)
    x, v, norms = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct((k, c, batch), it.x.dtype),
                   jax.ShapeDtypeStruct((k, r, batch), it.x.dtype),
                   jax.ShapeDtypeStruct((NORMS, batch), it.x.dtype)],
        grid=(pl.cdiv(batch, block),),
        in_specs=[whole((2,)), pl.BlockSpec((block,), lambda p: (p,)),
                  *(whole(a.shape) for a in shared),
                  columns(c), columns(r), columns(r), columns(c), columns(r)],
        out_specs=[columns(c), columns(r), pl.BlockSpec((NORMS, block), lambda p: (0, p))],
        compiler_params=pallas_triton.CompilerParams(num_warps=warps, num_stages=1),
        interpret=interpret)(jnp.stack([jnp.asarray(active, jnp.int32), jnp.int32(0)]),
                             running.astype(jnp.int32), *shared, *vectors)
    return (x.reshape(k * c, batch), v.reshape(k * r, batch)), norms
